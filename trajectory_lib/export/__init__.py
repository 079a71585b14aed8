"""From a joint path to something a robot runs: time parameterisation (toppra) and ROS 2 bags (rosbags)."""
