"""Input and output of the pipeline: recordings, replay, ROS 2 bags and Oculus pings.

- :mod:`core.io.recording`: recording every message to MCAP, and reading recordings back;
- :mod:`core.io.replay`: a recording or a ROS 2 bag played back as a vehicle;
- :mod:`core.io.rosbag`: ROS 2 bags (MCAP storage) to and from ``core.types`` messages;
- :mod:`core.io.oculus`: Blueprint Subsea Oculus pings from a file or a TCP stream.
"""
