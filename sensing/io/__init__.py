"""Readers and writers of recording files; every reader returns a :class:`sensing.recording.Recording`."""
