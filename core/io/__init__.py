"""Input and output of the pipeline: the one place in core that touches files, threads and sockets.

Recordings (one MCAP file of every message, see :mod:`core.io.schemas` for the format):

- :mod:`core.io.schemas`: the format: topics and their schema names, the Foxglove and tiltscan
  JSON schemas, frame names, the MCAP profile, and :class:`~core.io.schemas.RecordingError`;
- :mod:`core.io.codec`: our message types to and from the JSON bytes on each channel, and the
  lossless point-cloud layout;
- :mod:`core.io.snapshot`: the :class:`~core.io.snapshot.StartSnapshot` a recording begun in the
  middle of a session starts with (map, e-stop, failsafes, mission progress), taken from a live
  Autonomy and given to a replay's;
- :mod:`core.io.writer`: the :class:`~core.io.writer.Recorder`, which encodes and writes on a
  thread of its own and closes a chunk at least once a second (and fsyncs it, if asked), so a
  killed run stays readable;
- :mod:`core.io.scan`: any MCAP file read front to back without its summary, every CRC checked,
  the first damage reported with its byte offset;
- :mod:`core.io.reader`: a recording's messages decoded in order, and the check behind
  ``tiltscan recording check``.

Other sources and sinks:

- :mod:`core.io.replay`: a recording or a ROS 2 bag played back as a
  :class:`core.vehicle.Vehicle`, and a headless replay through a fresh Autonomy;
- :mod:`core.io.rosbag`: ROS 2 bags (MCAP storage) decoded to ``core.types`` messages, and
  exported from them;
- :mod:`core.io.oculus`: Blueprint Subsea Oculus SimplePingResult messages, from a file or a TCP
  stream, as sonar frames; SimpleFire and the status broadcast, encoded and parsed;
- :mod:`core.io.oculus_link`: :class:`~core.io.oculus_link.OculusSonar`, the live link to an
  Oculus (SimpleFire, the ping stream with reconnection, bad input counted, raw recording).
"""
