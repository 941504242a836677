"""The daemon's own recording: every cycle's whole story in one MCAP file, and its replay.

``options`` (light: the configuration imports it), ``codec`` (the exact encoding of a
cycle, shared by the writer and the replay), ``writer`` (the background thread behind a
bounded queue), ``replay`` (``wmmd replay``). docs/recording.md.
"""
