"""glyco_ros: the ROS 2 plumbing every node shares (bottom layer; imports no node package)."""
