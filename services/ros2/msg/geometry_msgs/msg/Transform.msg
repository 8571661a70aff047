# generated from the rosbags ROS 2 Jazzy type store (fields and constants, no comments)
geometry_msgs/Vector3 translation
geometry_msgs/Quaternion rotation
