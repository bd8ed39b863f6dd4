"""The worker side and the `mhit` command line: the composition root that calls into mhit_core and server."""
