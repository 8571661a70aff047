# generated from the rosbags ROS 2 Jazzy type store (fields and constants, no comments)
geometry_msgs/Twist twist
float64[36] covariance
