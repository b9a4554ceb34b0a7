"""Impacts from a config: the TOML schema and presets (:mod:`~jaxsph.impact.config`), bodies and impact
geometry (:mod:`~jaxsph.impact.scenario`, :mod:`~jaxsph.impact.hydrostatic`), the model and the run's plan built
from a config (:mod:`~jaxsph.impact.model`), the production run with its directory and resume
(:mod:`~jaxsph.impact.runner`), the whole chain -- fragmentation, handoff, reaccumulation, analysis
(:mod:`~jaxsph.impact.pipeline`) -- and sweeps of whole impacts over angle, speed and flaw seed
(:mod:`~jaxsph.impact.sweep`)."""

from jaxsph.impact.config import Config, load, loads, validate, preset, preset_text, to_text
from jaxsph.impact.model import (Plan, plan, materials_of, model_of, stepper_of, post_inputs, run_inputs,
                                 snapshot_inputs)
from jaxsph.impact.scenario import Body, Impact, build
from jaxsph.impact.runner import run, RunError
from jaxsph.impact.pipeline import reaccumulate_file

__all__ = ["load", "loads", "validate", "preset", "preset_text", "to_text", "Config", "Plan", "plan", "materials_of",
           "model_of", "stepper_of", "post_inputs", "run_inputs", "snapshot_inputs", "Body", "Impact", "build", "run",
           "RunError", "reaccumulate_file"]
