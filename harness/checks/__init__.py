"""Checks of the methods and the harness: ``contract`` (every registered guide's sampling against its
pdf, its integral, unbiasedness), ``stress`` (poisoned passes, extreme inputs), ``robust`` (the
harness's own failure modes: bad input, SIGKILL and resume, corrupt cells) and ``regress`` (the CI
gate: per-method relMSE thresholds derived over CPU code paths).
"""
