"""Demonstrations in the field's formats: LeRobotDataset v3.0 (pyarrow) and robomimic HDF5."""
