"""tiltscan core: the pipeline's computation.

``core`` holds the message types, the configuration, the frame transforms, perception, planning,
control and the autonomy that composes them: functions and objects that turn messages into
messages, driven by whoever calls them. :mod:`core.io` is the one place in core that touches
the outside world: recording and data files (MCAP recordings, ROS 2 bags, Oculus pings), a
thread (the recorder's writer thread) and sockets (the Oculus TCP reader). Two narrow
exceptions read or write files outside it: :mod:`core.config` loads and saves configuration
TOML files, and :mod:`core.control.codegen` compiles the NMPC's C solver into a cache
directory. Nothing in core imports ``sim`` or ``console``.
"""
