"""mhit_core: the science of the project, a library with no web code.

SRB pretraining (paper Sec. III) -> the lambda homotopy (Sec. IV-A) -> full-body MuJoCo dynamics (Sec. IV-B, IV-C).
This package never imports `server`, `jobs` or `web`.
"""
