"""mhit_core.robot."""
