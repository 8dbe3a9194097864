"""ROS bags into sonarmap: read ``.bag``/``.db3``/``.mcap`` with rosbags, group Range readings into firings,
send them through the normal robot protocol (``sonarmap import``)."""
