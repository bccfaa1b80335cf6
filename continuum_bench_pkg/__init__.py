"""continuum_bench: a MuJoCo benchmark and Gymnasium env for vision-based continuum robot control.

`import continuum_bench` registers the Gymnasium ids (ContinuumBench/TendonRobot-v0, ...).
"""

__version__ = "0.1.0"

from continuum_bench import envs as _envs  # noqa: E402,F401  (registers the env ids)
