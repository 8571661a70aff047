# generated from the rosbags ROS 2 Jazzy type store (fields and constants, no comments)
std_msgs/Header header
geometry_msgs/Pose[] poses
