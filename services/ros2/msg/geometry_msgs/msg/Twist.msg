# generated from the rosbags ROS 2 Jazzy type store (fields and constants, no comments)
geometry_msgs/Vector3 linear
geometry_msgs/Vector3 angular
