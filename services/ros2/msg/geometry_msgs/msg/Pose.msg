# generated from the rosbags ROS 2 Jazzy type store (fields and constants, no comments)
geometry_msgs/Point position
geometry_msgs/Quaternion orientation
