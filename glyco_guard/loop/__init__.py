"""The in-process closed loop: the nodes' cores wired in one process, no ROS."""
