# generated from the rosbags ROS 2 Jazzy type store (fields and constants, no comments)
builtin_interfaces/Time stamp
string frame_id
