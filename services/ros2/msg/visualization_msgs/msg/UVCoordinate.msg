# generated from the rosbags ROS 2 Jazzy type store (fields and constants, no comments)
float32 u
float32 v
