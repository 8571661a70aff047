# generated from the rosbags ROS 2 Jazzy type store (fields and constants, no comments)
float32 r
float32 g
float32 b
float32 a
