"""jaxsph: differentiable SPH for solid-body collisions, in JAX.

The packages follow the phases of an impact (README, "Architecture"); each uses only those below it:

    materials   equations of state, material records and the library (SI units, sources)
    sph         neighbour search, the pair loop, equation terms, time steppers, the one step loop
                with its two policies (adaptive; fixed-capacity for gradients), the run driver
    solids      tensor algebra, yield models, fracture (Weibull flaws, Grady-Kipp), the solid model
    gravity     self-gravity (direct sum, particle mesh) and the Barnes-Hut tree
    post        fragments, bound mass, SFDs, energetics and scaling laws, run analysis
    nbody       spheres, collisions, reaccumulation, the SPH-to-sphere handoff
    impact      config schema and presets, scenario, model building, runs, the whole chain,
                sweeps of whole impacts (angle x speed x flaw seed)
    verify      verification problems against exact solutions, with their verdicts
    fit         the differentiable experiment, objectives, gradient estimators, calibration,
                the experiment's vmapped ensembles, Q*_D

The top-level modules are the ground floor: ``state`` (the particle pytree), ``space``, ``kernels``,
``lattice``, ``io`` (HDF5 snapshots, atomic writers), ``schema`` (config building blocks and typed
records), ``capacity`` (grow a fixed capacity and run again), ``logs``, ``plotting``, ``constants``;
``cli`` is the command line.  The names below are the ones most users need.
"""

__version__ = "0.1.0"

from jaxsph.constants import G_SI
from jaxsph.fit.calibrate import calibrate
from jaxsph.fit.ensemble import sweep as ensemble
from jaxsph.fit.experiment import Experiment, make_experiment
from jaxsph.fit.qstar import find_qstar
from jaxsph.formats import convert_file, read_ss, write_ss, write_xdmf
from jaxsph.impact.config import Config, load as load_config, preset
from jaxsph.impact.model import plan
from jaxsph.impact.pipeline import impact as run_impact, reaccumulate_file
from jaxsph.impact.runner import run
from jaxsph.impact.sweep import resume as resume_sweep, sweep as sweep_impacts
from jaxsph.io import read_snapshot, write_snapshot
from jaxsph.kernels import CubicSpline
from jaxsph.materials import MaterialSet, material
from jaxsph.nbody import NBody, Spheres
from jaxsph.post import analyze_run, analyze_snapshot, friends_of_friends
from jaxsph.schema import ConfigError
from jaxsph.solids import Solid
from jaxsph.sph.integrate import make_stepper
from jaxsph.sph.engine import Adaptive, FixedSteps
from jaxsph.sph.simulate import simulate
from jaxsph.state import ParticleState, make_state

__all__ = ["__version__", "G_SI", "Adaptive", "Config", "ConfigError", "CubicSpline", "Experiment", "FixedSteps",
           "MaterialSet", "NBody", "ParticleState", "Solid", "Spheres", "analyze_run", "analyze_snapshot",
           "calibrate", "convert_file", "ensemble", "find_qstar", "friends_of_friends", "load_config", "make_experiment",
           "make_state", "make_stepper", "material", "plan", "preset", "read_snapshot", "read_ss",
           "reaccumulate_file", "resume_sweep", "run", "run_impact", "simulate", "sweep_impacts", "write_snapshot",
           "write_ss", "write_xdmf"]
