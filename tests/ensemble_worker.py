"""Run a tiny angle ensemble in a fresh process (the device count and the
distributed runtime must be set before JAX starts); used by test_ensemble.py.

    python ensemble_worker.py OUT.npz single|sharded [DEVICES [MEMBERS]]
    python ensemble_worker.py OUT.npz process PID NPROC PORT   (2 local devices each)
"""

import os
import sys

out, mode = sys.argv[1], sys.argv[2]
flags = os.environ.get("XLA_FLAGS", "") + " --xla_cpu_experimental_ynn_fusion_type=-reduce"
if mode == "sharded":
    flags += f" --xla_force_host_platform_device_count={int(sys.argv[3])}"
if mode == "process":
    flags += " --xla_force_host_platform_device_count=2"
os.environ["XLA_FLAGS"] = flags

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
if mode == "process":
    pid, nproc, port = map(int, sys.argv[3:6])
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=nproc, process_id=pid,
                               initialization_timeout=60, heartbeat_timeout_seconds=20)

import numpy as np  # noqa: E402

from jaxsph.impact import config# noqa: E402
from jaxsph.fit.ensemble import run_batch  # noqa: E402
from jaxsph.fit.experiment import make_experiment  # noqa: E402
from jaxsph.fit.objectives import default_observation  # noqa: E402

ANGLES = np.array([0.0, 20.0, 40.0, 60.0])
SPEEDS = np.full(4, 5000.0)
cfg = config.validate(config.preset("seed-1km", particles=120))
exp = make_experiment(cfg, end_time=0.25, margin=1.5)
obs = default_observation(exp.target_radius)
k = int(sys.argv[4]) if mode == "sharded" and len(sys.argv) > 4 else len(ANGLES)  # fewer: padded batch
res = run_batch(exp, obs, ANGLES[:k], SPEEDS[:k], shard=mode != "single")
if mode != "process" or jax.process_index() == 0:
    np.savez(out, devices=len(jax.devices()), **{k: v for k, v in res.items()})
if mode == "process":
    jax.distributed.shutdown()
