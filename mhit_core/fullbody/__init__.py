"""mhit_core.fullbody."""
