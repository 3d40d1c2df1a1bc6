"""sensing: recordings, readers and writers, mocap to curvature, state estimation, learned sensor
regressors and the contact-force observer.  Builds on :mod:`sysid`, never the reverse."""

from sensing.io.recording import Channel, Gap, Recording

__all__ = ["Channel", "Gap", "Recording"]
