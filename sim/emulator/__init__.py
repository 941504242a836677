"""CiA 402 drives played on a CAN bus (``wmmd emulate``), physics from the MuJoCo model.

Written from CiA 301 / CiA 402 and the public LWA4 facts, independently of the master in
``drivers.canopen`` (docs/emulator.md): its own state machine (``ds402``), dictionaries
(``dictionary``), frames (``frames``) and monotonic clock (``clock``).
"""
