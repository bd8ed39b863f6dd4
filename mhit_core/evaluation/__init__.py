"""mhit_core.evaluation."""
