"""mjxnav's throughput benchmarks (`python -m benchmarks.bench`, run from the repository root).

Not part of the installed package: this folder stubs the vehicle, wraps brax and patches
`jax.device_put_replicated` for brax where needed, none of which belongs in the library users
import. Modules: `bench` (the command line, the env section), `harness` (settings, timing,
the benchmarked env), `stages`, `training` (ppo and brax), `scaling`, `report` (JSON and
markdown), `brax_compat` (the shim and the brax wrapping). benchmarks/README.md explains the
numbers.
"""
