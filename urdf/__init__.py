"""The robot (7-DoF arm + 7-DoF three-finger hand), shipped as package data ``torch_gpis.urdf``."""
