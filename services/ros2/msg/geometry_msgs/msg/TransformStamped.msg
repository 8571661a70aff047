# generated from the rosbags ROS 2 Jazzy type store (fields and constants, no comments)
std_msgs/Header header
string child_frame_id
geometry_msgs/Transform transform
