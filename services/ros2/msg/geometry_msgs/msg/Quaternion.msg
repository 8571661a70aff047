# generated from the rosbags ROS 2 Jazzy type store (fields and constants, no comments)
float64 x
float64 y
float64 z
float64 w
