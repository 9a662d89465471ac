"""The rendering engine: one wavefront path tracer that every guiding method plugs into.

``backend`` starts Mitsuba/Dr.Jit (libLLVM, variant); ``loading`` turns a scene name or XML path into a
Mitsuba scene at a resolution; ``analysis`` finds what a scene needs (smooth lobes, emitters) so the
tracer can skip the rest; ``tracer`` renders passes through the guide contract (``methods.base``);
``records`` assembles the training records a pass collects; ``lane_rng`` gives compacted wavefronts
their own random streams. Nothing here knows about experiments, tables or checks.
"""
