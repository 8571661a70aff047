# generated from the rosbags ROS 2 Jazzy type store (fields and constants, no comments)
std_msgs/Header header
string format
uint8[] data
