# generated from the rosbags ROS 2 Jazzy type store (fields and constants, no comments)
string filename
uint8[] data
