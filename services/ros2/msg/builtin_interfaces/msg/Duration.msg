# generated from the rosbags ROS 2 Jazzy type store (fields and constants, no comments)
int32 sec
uint32 nanosec
