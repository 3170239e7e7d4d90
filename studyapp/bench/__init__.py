"""Benchmarks behind `studyapp bench NAME`: each prints its own figures, none is a unit test.

A benchmark module defines ``add_arguments(parser)``, ``run(args) -> dict`` (plain JSON-able figures) and
``format_text(result) -> str``. Modules are imported only when their benchmark is asked for, so heavy
libraries (torch, pybullet) load only then.
"""

BENCHES: dict[str, tuple[str, str]] = {
    # name: (module, one-line help)
    "ta": (
        "studyapp.bench.ta",
        "trajectory adaptation step (field, U, R, GICP) vs the straightforward reference",
    ),
    "policy": ("studyapp.bench.policy", "action-chunk latency per method (observation to 8 actions)"),
    "loop": (
        "studyapp.bench.loop",
        "one simulated trial through the runner: achieved rates, latencies, misses",
    ),
    "tui": (
        "studyapp.bench.tui",
        "the app's cost to the loop: one real-time trial without the app and with its live view drawing",
    ),
    "sim": ("studyapp.bench.sim", "one 500-step simulated trial: physics, rendering and point-cloud time"),
    "motion": (
        "studyapp.bench.motion",
        "per arm speed and method on the same sim-benchmark scenarios: ratio, insertion, completions, ends",
    ),
    "replay": ("studyapp.bench.replay", "a 500-step recording replayed: time to first draw, scrub latency"),
    "dryrun": (
        "studyapp.bench.dryrun",
        "a sweep's trials per hour on each engine (this process, a pool of 2, Ray x2) and a cluster projection",
    ),
}
