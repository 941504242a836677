"""CiA 402 drives played on a CAN bus (``wmmd emulate``), physics from the MuJoCo model."""
