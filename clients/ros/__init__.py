"""ROS into sonarmap without ROS installed: bags (``sonarmap import``: read ``.bag``/``.db3``/``.mcap`` with
rosbags, group Range readings into firings, send them through the normal robot protocol) and live robots
whose topics are on zenoh (``sonarmap ros2-bridge``: the same firings online, the map published back)."""
