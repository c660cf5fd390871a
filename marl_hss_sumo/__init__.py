"""MARL-HSS on SUMO: safe multi-agent lane changing for CAVs at a highway on-ramp."""

__version__ = "0.3.0"
