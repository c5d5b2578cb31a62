"""The lab in a box: simulated robots with their ROS 2 sides and an OptiTrack-like mocap stream
(``sim``, ``natnet``, ``cli``), for rehearsing a hardware run on one machine."""
