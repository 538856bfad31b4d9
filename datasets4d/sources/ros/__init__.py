"""ROS 1/2 bags and MCAP files: one MessageLog protocol with a rosbag and an mcap backend."""
