"""Fitting material and impact parameters to reference observables with optax.

``jaxsph calibrate CONFIG.toml --out DIR`` (or :func:`calibrate`) reads a
``[calibration]`` config (schema ``CALIBRATION`` / ``PARAMETER`` /
``OBJECTIVE`` below, every key with its unit), freezes the impact as an
``experiment.Experiment``, and minimises

    L(theta) = sum_k w_k misfit_k(observe(run(p(theta))), reference)

(``objectives.loss_terms``) over the chosen parameters.  theta is ln p for a
parameter with ``log = true`` (the default for positive ones), p otherwise;
bounds [lower, upper] are enforced by projection after every update.
Optimisers: optax ``adam`` (learning rate in theta units, so 0.05 is a ~5 %
step of a log parameter) or ``lbfgs`` (optax's L-BFGS with its zoom line
search: several loss evaluations per iteration).

The reference is a file (``reference.csv``, schema in
:data:`REFERENCE_COLUMNS`), a twin (the same experiment at ``truth`` values,
written to ``DIR/reference.csv`` and read back through the same reader), or a
published law (``kind = "law"``, ``law_reference``): an ensemble of impacts at
the Q/Q*_D of ``q_ratios`` (Q*_D of Benz & Asphaug 1999) whose M_LR/M_tot must
follow Leinhardt & Stewart (2012) or BA99's linear law; the loss is then the
mean squared misfit over the members, the ensemble is written to
``DIR/law_reference.csv`` and ``result.json`` lists the fitted values beside
the material library's published ones.

Gradients: ``autodiff`` (reverse mode through the run), ``smoothed``
(``estimators``: the gradient of the loss averaged over a ball, from 2n + 1 runs),
for horizons past the onset of chaos in the damage dynamics, where reverse
mode is exact for the realised trajectory and useless for the trend, or
``auto`` (the default): reverse mode, checked every ``check_every``
iterations against a central difference of step ``check_sigma`` along one random
direction (2 runs, ``estimators.directional_check``); at the first
disagreement beyond ``check_tolerance`` a warning names the iteration and the
fit goes on with ``smoothed`` (with ``autodiff``, or with lbfgs, the check
only warns).  The trajectory records the estimator and each check.

Outputs in DIR: ``config.toml``, ``reference.csv``, ``trajectory.csv`` (one row
per iteration: loss, each term, each parameter, gradient norm, wall time),
``checkpoint.eqx`` (the last iterate and the optimiser state, written
atomically, what ``--resume`` restarts from), ``result.json`` (the best
iterate, i.e. the lowest loss, is the result; the last one is there too) and the figures
``loss.png``, ``parameters.png``, ``fit.png``.
"""

from __future__ import annotations

from dataclasses import dataclass
import csv
import json
import math
import os
import time
import tomllib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxsph import __version__
from jaxsph.capacity import grow_until_fits
from jaxsph.impact import config as _config
from jaxsph.fit import estimators, law_reference
from jaxsph.io import atomic_write, write_csv
from jaxsph.logs import log_to, logger
from jaxsph.schema import NUM, ConfigError, Key, check_table, choice, freeze, int_at_least, is_number, positive, record
from jaxsph.fit.experiment import PARAMETERS, Experiment, check_names, make_experiment
from jaxsph.fit.objectives import TERMS, Observation, default_observation, loss_terms

CALIBRATION = {
    "run": Key("seed-1km", "", "the impact: a preset name or a run-config path (relative to this file)", None, (str,)),
    "particles": Key(0, "", "target particle count override (0 = the run config's)", None, (int,)),
    "end_time": Key(0.1, "s", "length of the simulated impact behind every loss evaluation", positive, NUM),
    "optimizer": Key("adam", "", "\"adam\" or \"lbfgs\" (quasi-Newton with line search)", choice("adam", "lbfgs")),
    "iterations": Key(30, "", "optimiser iterations", int_at_least(1), (int,)),
    "learning_rate": Key(0.05, "theta", "adam step size in the optimisation variables (ln p for log parameters)",
                         positive, NUM),
    "learning_rate_decay": Key(0.95, "", "adam: the step size is multiplied by this every iteration (Adam's "
                               "normalised steps otherwise keep their size and drift past a flat minimum)",
                               positive, NUM),
    "tolerance": Key(1e-10, "", "stop when the loss falls below this", positive, NUM),
    "width": Key(0.1, "ln strain", "smooth flaw-activation width (fracture.GradyKipp.width)", positive, NUM),
    "checkpoint_every": Key(1, "", "iterations between checkpoints", int_at_least(1), (int,)),
    "step_margin": Key(1.5, "", "step capacity of the scan over the steps an adaptive run needs at the config's, "
                       "the start and the truth values (stiffer materials need more steps)", positive, NUM),
    "gradient": Key("auto", "", "\"autodiff\" (reverse mode through the run), \"smoothed\" (the gradient of the "
                    "loss averaged over a ball of radius sigma sqrt(d), d parameters, from 2n + 1 runs, "
                    "jaxsph.fit.estimators: for horizons where the damage dynamics are chaotic and reverse mode "
                    "returns noise) or \"auto\" (reverse mode while the gradient check agrees with it, then "
                    "smoothed for the rest of the fit; with lbfgs the check only warns)",
                    choice("auto", "autodiff", "smoothed")),
    "check_every": Key(5, "", "autodiff/auto: a gradient check every this many iterations (and at the first): the "
                       "directional derivative along one random direction by reverse mode against the central "
                       "difference of step check_sigma (2 runs); 0 = never", int_at_least(0), (int,)),
    "check_sigma": Key(1e-3, "theta", "autodiff/auto: the gradient check's step along its direction (in ln p for "
                       "log parameters: 1e-3 = +-0.1 %); small, so that the curvature of the loss does not count as "
                       "a disagreement (a 2 % step in Weibull m moves every flaw threshold by ~1.6 activation "
                       "widths); past the onset of chaos reverse mode is off by orders of magnitude at any step",
                       positive, NUM),
    "check_tolerance": Key(0.5, "", "autodiff/auto: the check disagrees when |g.u - dL/du| > tolerance x "
                           "max(|g.u|, |dL/du|)", positive, NUM),
    "sigma": Key(0.2, "theta", "smoothed (and auto once it falls back): perturbation scale sigma in the "
                 "optimisation variables (ln p for log parameters: 0.2 = +-20 %)", positive, NUM),
    "directions": Key(0, "", "smoothed (and auto once it falls back): antithetic directions n per gradient (0 = "
                      "one per parameter)",
                      int_at_least(0), (int,)),
    "seed": Key(0, "", "jax.random seed of the smoothed estimator's and the gradient check's directions "
                "(iteration i uses fold_in(seed, i))", None,
                (int,)),
}
PARAMETER = {
    "start": Key(None, "SI", "starting value", None, NUM),
    "lower": Key(None, "SI", "lower bound (default: none; > 0 for log parameters)", None, NUM),
    "upper": Key(None, "SI", "upper bound (default: none)", None, NUM),
    "log": Key(None, "", "optimise ln p (default: true for positive parameters)", None, (bool,)),
}
# the two largest-body fractions are off by default: early in an impact neither is settled
OBJECTIVE = {k: Key(0.0 if k.startswith("largest_") else 1.0, "", f"weight of the {k} misfit", None, NUM)
             for k in TERMS}
REFERENCE = {
    "kind": Key("twin", "", "\"twin\" (generated at the truth values), \"file\" (a reference.csv) or \"law\" (a "
                "published largest-remnant law over an ensemble of impacts, jaxsph.fit.law_reference)",
                choice("twin", "file", "law")),
    "truth": Key(None, "SI", "twin: parameter values that generate the reference", None, (dict,)),
    "file": Key(None, "", "file: path of a reference.csv (relative to this file)", None, (str,)),
    "law": Key("ls2012", "", "law: \"ls2012\" (Leinhardt & Stewart 2012) or \"ba99\" (Benz & Asphaug 1999 "
               "linear)", choice("ls2012", "ba99")),
    "q_ratios": Key([0.5, 1.0, 1.5], "", "law: Q/Q*_D of the ensemble's impacts (Q*_D: Benz & Asphaug 1999 for the "
                    "target at the run's speed; the projectile radius is set for each)", None, (list,)),
    "observable": Key("largest_intact", "", "law: the model's M_LR/M_tot, \"largest_intact\" (intact, "
                      "strength regime) or \"largest_remnant\" (bound clump, gravity regime)",
                      choice("largest_intact", "largest_remnant")),
}
# reference.csv: one row per bin; lower/upper are the bin in the unit named per observable
REFERENCE_COLUMNS = ("observable", "lower", "upper", "unit", "value")
REFERENCE_UNITS = {"largest_remnant": "1", "largest_intact": "1", "sfd": "m", "speeds": "m/s", "damage": "1"}


Parameter = record("Parameter", PARAMETER, "One [calibration.parameters.NAME] table.", module=__name__)
Reference = record("Reference", REFERENCE, "[calibration.reference]: what the fit is measured against.",
                   module=__name__)
Calibration = record("Calibration", CALIBRATION, "A validated calibration config (:func:`loads`). Beside the "
                     "[calibration] keys: ``base_dir`` (the directory relative paths start from), ``parameters`` "
                     "(name -> :class:`Parameter`), ``objective`` (term -> weight) and ``reference``.",
                     tables={"base_dir": str, "parameters": dict, "objective": dict, "reference": Reference},
                     module=__name__)


class CalibrationError(RuntimeError):
    """The fit cannot go on (non-finite loss or gradient, bad reference)."""


# -- config ---------------------------------------------------------------------------------------

def load(path: str) -> tuple[Calibration, str]:
    with open(path, encoding="utf-8") as f:
        text = f.read()
    return loads(text, os.path.dirname(os.path.abspath(path))), text


def loads(text: str, base_dir: str = ".") -> Calibration:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"calibration config is not valid TOML: {e}") from None
    if set(raw) != {"calibration"}:
        raise ConfigError(f"a calibration config has one [calibration] table; got sections {sorted(raw)}")
    raw = dict(raw["calibration"])
    params_raw = raw.pop("parameters", None)
    obj_raw = raw.pop("objective", {})
    ref_raw = raw.pop("reference", {})
    cfg = check_table(raw, CALIBRATION, "calibration")
    if not isinstance(params_raw, dict) or not params_raw:
        raise ConfigError("calibration.parameters: give at least one [calibration.parameters.NAME] table; "
                          f"names: {sorted(PARAMETERS)}")
    try:
        check_names(params_raw)
    except ValueError as e:
        raise ConfigError(f"calibration.parameters: {e}") from None
    cfg["parameters"] = {}
    for name, t in params_raw.items():
        where = f"calibration.parameters.{name}"
        p = check_table(t, PARAMETER, where, required=("start",))
        positive = PARAMETERS[name][3]
        p["log"] = positive if p["log"] is None else p["log"]
        if p["log"] and not positive:
            raise ConfigError(f"{where}.log = true: {name} may be <= 0, it cannot be optimised in log space")
        lo, hi, x0 = p["lower"], p["upper"], p["start"]
        if positive and not x0 > 0:
            raise ConfigError(f"{where}.start = {x0!r}: must be > 0 ({PARAMETERS[name][2]})")
        if p["log"] and lo is not None and not lo > 0:
            raise ConfigError(f"{where}.lower = {lo!r}: a log parameter needs lower > 0")
        if lo is not None and hi is not None and not lo < hi:
            raise ConfigError(f"{where}: lower = {lo!r} must be below upper = {hi!r}")
        if (lo is not None and x0 < lo) or (hi is not None and x0 > hi):
            raise ConfigError(f"{where}: the bounds [{lo}, {hi}] exclude start = {x0!r}")
        cfg["parameters"][name] = p
    if cfg["gradient"] == "autodiff":
        unused = sorted(k for k in ("sigma", "directions") if k in raw)
        if unused:
            raise ConfigError(f"calibration.{unused[0]}: only used by the smoothed estimator (gradient is "
                              f"\"autodiff\")")
    if cfg["gradient"] != "smoothed" and cfg["check_every"] == 0:
        unused = sorted(k for k in ("check_sigma", "check_tolerance") if k in raw)
        if unused:
            raise ConfigError(f"calibration.{unused[0]}: not used with check_every = 0 (no gradient check)")
    if cfg["gradient"] == "smoothed":
        unused = sorted(k for k in ("check_every", "check_sigma", "check_tolerance") if k in raw)
        if unused:
            raise ConfigError(f"calibration.{unused[0]}: not used with gradient = \"smoothed\" (the smoothed "
                              f"gradient is not checked against itself)")
    if cfg["optimizer"] == "lbfgs" and cfg["gradient"] == "smoothed":
        raise ConfigError("calibration.optimizer = \"lbfgs\": its line search needs exact values and gradients; "
                          "with gradient = \"smoothed\" use \"adam\"")
    ref = check_table(ref_raw, REFERENCE, "calibration.reference")
    if ref["kind"] == "law" and obj_raw:
        raise ConfigError("calibration.objective: not used with reference.kind = \"law\" (the loss is the mean "
                          "squared misfit of reference.observable); remove the table")
    cfg["objective"] = check_table(obj_raw, OBJECTIVE, "calibration.objective")
    if ref["kind"] != "law" and not any(w > 0 for w in cfg["objective"].values()):
        raise ConfigError("calibration.objective: every weight is 0; give at least one positive weight")
    own = {"law": ("law", "q_ratios", "observable"), "twin": ("truth",), "file": ("file",)}
    for kind, keys in own.items():
        stray = [k for k in keys if k in ref_raw and kind != ref["kind"]]
        if stray:
            raise ConfigError(f"calibration.reference.{stray[0]}: belongs to kind = \"{kind}\", not to kind = "
                              f"\"{ref['kind']}\"")
    if ref["kind"] == "law":
        q = ref["q_ratios"]
        if not q or not all(is_number(v) and v > 0
                            for v in q):
            raise ConfigError(f"calibration.reference.q_ratios = {q!r}: give a non-empty list of positive numbers")
        if len({f"{v:g}" for v in q}) != len(q):
            raise ConfigError(f"calibration.reference.q_ratios = {q!r}: the values must be distinct")
    elif ref["kind"] == "twin":
        if not ref["truth"]:
            raise ConfigError("calibration.reference.truth: a twin experiment needs the true parameter values")
        try:
            check_names(ref["truth"])
        except ValueError as e:
            raise ConfigError(f"calibration.reference.truth: {e}") from None
        for name, v in ref["truth"].items():
            ok = is_number(v)
            if not ok or (PARAMETERS[name][3] and not v > 0):
                raise ConfigError(f"calibration.reference.truth.{name} = {v!r}: must be a finite number"
                                  f"{' > 0' if PARAMETERS[name][3] else ''} ({PARAMETERS[name][2] or '-'})")
    elif not ref["file"]:
        raise ConfigError("calibration.reference.file: kind = \"file\" needs the path of a reference.csv")
    return freeze(Calibration, {k: cfg[k] for k in CALIBRATION}, base_dir=base_dir,
                  parameters={n: freeze(Parameter, p) for n, p in cfg["parameters"].items()},
                  objective=cfg["objective"], reference=freeze(Reference, ref))


def run_config(cfg: Calibration) -> _config.Config:
    """The validated run config of the impact behind a calibration."""
    return _config.validate(raw_run_config(cfg))


def raw_run_config(cfg: Calibration) -> dict:
    """The run config (as read, with the particle override) of the impact behind a calibration."""
    run = cfg.run
    if run in _config.PRESETS:
        raw = _config.preset(run)
    else:
        path = run if os.path.isabs(run) else os.path.join(cfg.base_dir, run)
        if not os.path.exists(path):
            raise ConfigError(f"calibration.run = {run!r}: neither a preset ({sorted(_config.PRESETS)}) nor a file")
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    if cfg.particles:
        target = raw.get("impact", {}).get("target", "target")
        bodies = [b for b in raw.get("bodies", []) if b.get("name") == target] or raw.get("bodies", [])[:1]
        if not bodies:
            raise ConfigError(f"calibration.run = {run!r}: the run config has no bodies")
        bodies[0]["particles"] = int(cfg.particles)
        bodies[0].pop("spacing", None)
    return raw


# -- reference files ------------------------------------------------------------------------------

def write_reference(path: str, obs: Observation, values: dict) -> None:
    rows = [(k, "", "", "1", float(values[k])) for k in ("largest_remnant", "largest_intact")]
    rows += [("sfd", float(d), "", "m", float(n)) for d, n in zip(obs.sfd_diameters, values["sfd"])]
    for k, edges in (("speeds", obs.speed_edges), ("damage", obs.damage_edges)):
        rows += [(k, float(a), float(b), REFERENCE_UNITS[k], float(h))
                 for a, b, h in zip(edges[:-1], edges[1:], values[k])]
    write_csv(path, rows, REFERENCE_COLUMNS)


def read_reference(path: str, dtype=jnp.float64) -> tuple[Observation, dict]:
    """(bins, reference values) from a reference.csv; every problem names the row and column."""
    if not os.path.exists(path):
        raise CalibrationError(f"reference file {path!r} does not exist")
    with open(path, newline="", encoding="utf-8") as f:
        rd = csv.DictReader(f)
        cols = tuple(rd.fieldnames or ())
        if cols != REFERENCE_COLUMNS:
            raise CalibrationError(f"{path}: columns {list(cols)}; expected exactly {list(REFERENCE_COLUMNS)} "
                                   f"(units: {REFERENCE_UNITS})")
        rows = list(rd)
    got: dict[str, list] = {k: [] for k in REFERENCE_UNITS}
    for n, r in enumerate(rows, start=2):
        k = r["observable"]
        if k not in REFERENCE_UNITS:
            raise CalibrationError(f"{path}:{n}: observable {k!r} is unknown; known: {sorted(REFERENCE_UNITS)}")
        if r["unit"] != REFERENCE_UNITS[k]:
            raise CalibrationError(f"{path}:{n}: {k} is given in {r['unit']!r}; it must be in "
                                   f"{REFERENCE_UNITS[k]!r} (SI)")
        try:
            lo = float(r["lower"]) if r["lower"] else None
            hi = float(r["upper"]) if r["upper"] else None
            val = float(r["value"])
        except ValueError:
            raise CalibrationError(f"{path}:{n}: lower/upper/value must be numbers, got {r}") from None
        if not math.isfinite(val) or val < 0:
            raise CalibrationError(f"{path}:{n}: value = {val!r} must be finite and >= 0")
        if k.startswith("largest_") and val > 1:
            raise CalibrationError(f"{path}:{n}: {k} = {val!r} is a mass fraction in [0, 1]")
        if k in ("sfd", "speeds") and (lo is None or lo <= 0):
            raise CalibrationError(f"{path}:{n}: {k} needs lower > 0 ({REFERENCE_UNITS[k]})")
        if k in ("speeds", "damage") and (lo is None or hi is None or not hi > lo):
            raise CalibrationError(f"{path}:{n}: {k} needs both lower and upper, upper > lower")
        got[k].append((lo, hi, val))
    ref: dict = {}
    defaults = default_observation(1.0, dtype)
    bins = {}
    for k in ("largest_remnant", "largest_intact"):
        if got[k]:
            ref[k] = jnp.asarray(got[k][0][2], dtype)
    if got["sfd"]:
        bins["sfd_diameters"] = jnp.asarray([r[0] for r in got["sfd"]], dtype)
        ref["sfd"] = jnp.asarray([r[2] for r in got["sfd"]], dtype)
    for k, field in (("speeds", "speed_edges"), ("damage", "damage_edges")):
        if got[k]:
            lo = [r[0] for r in got[k]]
            hi = [r[1] for r in got[k]]
            if any(abs(a - b) > 1e-12 * max(abs(a), 1.0) for a, b in zip(lo[1:], hi[:-1])):
                raise CalibrationError(f"{path}: the {k} bins must be contiguous (each lower = previous upper)")
            bins[field] = jnp.asarray(lo + [hi[-1]], dtype)
            ref[k] = jnp.asarray([r[2] for r in got[k]], dtype)
    if not ref:
        raise CalibrationError(f"{path}: no reference rows")
    obs = Observation(sfd_diameters=bins.get("sfd_diameters", defaults.sfd_diameters),
                      speed_edges=bins.get("speed_edges", defaults.speed_edges),
                      damage_edges=bins.get("damage_edges", defaults.damage_edges))
    return obs, ref


# -- the objective --------------------------------------------------------------------------------

class Transform(eqx.Module):
    """theta <-> p for the chosen parameters (ordered as ``names``)."""

    names: tuple = eqx.field(static=True)
    log: tuple = eqx.field(static=True)
    lower: jax.Array
    upper: jax.Array

    def to_params(self, theta) -> dict:
        return {n: (jnp.exp(theta[i]) if lg else theta[i]) for i, (n, lg) in enumerate(zip(self.names, self.log))}

    def to_theta(self, values: dict):
        # strongly typed like the bounds: a weakly typed start would compile the loss twice
        dt = self.lower.dtype
        return jnp.stack([jnp.log(jnp.asarray(values[n], dt)) if lg else jnp.asarray(values[n], dt)
                          for n, lg in zip(self.names, self.log)])

    def project(self, theta):
        return jnp.clip(theta, self.lower, self.upper)


def make_transform(params: dict, dtype=jnp.float64) -> Transform:
    names = tuple(params)
    log = tuple(bool(params[n].log) for n in names)

    def bound(n, key, default):
        v = getattr(params[n], key)
        if v is None:
            return default
        return math.log(v) if params[n].log else float(v)

    lower = jnp.asarray([bound(n, "lower", -jnp.inf) for n in names], dtype)
    upper = jnp.asarray([bound(n, "upper", jnp.inf) for n in names], dtype)
    return Transform(names, log, lower, upper)


def make_loss(exp: Experiment, obs: Observation, ref: dict, weights: dict, tf: Transform):
    """theta -> (loss, aux) with aux = (terms, observables, diagnostics)."""
    active = {k: w for k, w in weights.items() if w > 0 and k in ref}
    if not active:
        raise CalibrationError(f"no objective term has both a positive weight and reference data "
                               f"(weights {weights}, reference has {sorted(ref)})")

    def loss(theta):
        state, diag = exp.run(tf.to_params(theta))
        pred = exp.observe(state, obs)
        terms = loss_terms(pred, {k: ref[k] for k in active})
        total = sum(active[k] * terms[k] for k in active)
        return total, (terms, pred, diag)

    return loss


# -- the driver -----------------------------------------------------------------------------------

def _save_checkpoint(path, it, theta, opt_state, best):
    """The iterate, the optimiser state and the best loss so far, as equinox serialises a pytree's leaves
    (written atomically)."""
    leaves = (jnp.asarray(it), theta, opt_state, jnp.asarray(best))
    atomic_write(path, lambda tmp: eqx.tree_serialise_leaves(tmp, leaves))


def _load_checkpoint(path, theta_template, opt_state_template):
    """What :func:`_save_checkpoint` wrote; the templates give the pytree structure, shapes and dtypes."""
    like = (jnp.asarray(0), theta_template, opt_state_template, jnp.asarray(jnp.inf))
    it, theta, opt_state, best = eqx.tree_deserialise_leaves(path, like)
    return int(it), theta, opt_state, best


def _optimizer(cfg):
    if cfg.optimizer == "adam":
        return optax.adam(optax.exponential_decay(cfg.learning_rate, 1, cfg.learning_rate_decay))
    return optax.lbfgs()


def _open(cfg: Calibration | None, text: str | None, out_dir: str, resume: bool) -> tuple[Calibration, str]:
    """Setup: check the output directory (a fresh one, or a calibration to resume, whose stored config is the
    one used) and record the config; returns (cfg, text)."""
    if resume:
        if not os.path.exists(os.path.join(out_dir, "checkpoint.eqx")):
            raise CalibrationError(f"--resume {out_dir!r}: no checkpoint.eqx there to resume from")
        with open(os.path.join(out_dir, "config.toml"), encoding="utf-8") as f:
            stored = f.read()
        if text is not None and text != stored:
            raise CalibrationError(f"--resume {out_dir!r}: the given config differs from the stored config.toml")
        # relative paths in the config (run, reference.file) are relative to where it was first read
        with open(os.path.join(out_dir, "calibration.json"), encoding="utf-8") as f:
            base_dir = json.load(f)["base_dir"]
        return loads(stored, base_dir), stored
    if os.path.exists(os.path.join(out_dir, "trajectory.csv")):
        raise CalibrationError(f"{out_dir!r} already holds a calibration; use --resume or another --out")
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "config.toml"), "w", encoding="utf-8") as f:
        f.write(text)
    with open(os.path.join(out_dir, "calibration.json"), "w", encoding="utf-8") as f:
        json.dump({"version": __version__, "base_dir": os.path.abspath(cfg.base_dir)}, f)
    return cfg, text


@dataclass
class _Problem:
    """What is fitted: the parameter transform, the observation bins, the reference and the loss, with the
    experiment(s) it runs (one, or one per ensemble member of a law reference).  ``check`` lists the
    parameter points every experiment is sized for; :meth:`rebuild` re-sizes after adding to it."""

    cfg: Calibration
    raw_run: dict
    tf: Transform
    obs: Observation
    ref: dict | None
    check: list
    exp: Experiment | None = None
    mem: list | None = None
    loss: object = None
    qstar_source: str | None = None

    @property
    def law(self) -> bool:
        return self.cfg.reference.kind == "law"

    def experiment(self, run_cfg):
        c = self.cfg
        return make_experiment(run_cfg, end_time=c.end_time, width=c.width, margin=c.step_margin,
                               check=self.check, log=logger.info)

    def rebuild(self, exp: Experiment | None = None) -> None:
        if self.law:
            self.mem = law_reference.members(self.raw_run, self.cfg.reference.q_ratios,
                                             self.cfg.reference.law, self.experiment)
            self.loss = law_reference.make_loss(self.mem, self.obs, self.cfg.reference.observable, self.tf)
        else:
            self.exp = self.experiment(_config.validate(self.raw_run)) if exp is None else exp
            self.loss = make_loss(self.exp, self.obs, self.ref, self.cfg.objective, self.tf)


def _problem(cfg: Calibration, out_dir: str, resume: bool) -> _Problem:
    """The fit's reference -- a twin run at the truth values, a reference.csv, or a published law over an
    ensemble of impacts -- written to the output directory, and the loss against it."""
    raw_run = raw_run_config(cfg)
    ref_cfg = cfg.reference
    check = [{n: p.start for n, p in cfg.parameters.items()}]
    if ref_cfg.kind == "twin":
        check.append(dict(ref_cfg.truth))
    tf = make_transform(cfg.parameters)
    ref_path = os.path.join(out_dir, "reference.csv")
    if ref_cfg.kind == "law":
        qs, source = law_reference.qstar(raw_run)
        prob = _Problem(cfg, raw_run, tf, default_observation(float(_law_target_radius(raw_run))), None, check,
                        qstar_source=source)
        prob.rebuild()
        logger.info(f"law reference: {law_reference.LAW_NAMES[ref_cfg.law]} at Q*_D = {qs:.4g} J/kg ({source}); "
                    + "; ".join(f"Q/Q*_D = {m.q:.3f} (r_p = {m.projectile_radius:.4g} m): M_LR/M_tot = {m.target:.3f}"
                                for m in prob.mem))
        if not resume:
            _write_law_reference(os.path.join(out_dir, "law_reference.csv"), prob.mem, ref_cfg.law)
        return prob
    prob = _Problem(cfg, raw_run, tf, None, None, check)
    exp = prob.experiment(_config.validate(raw_run))
    if ref_cfg.kind == "twin" and not (resume and os.path.exists(ref_path)):
        obs0 = default_observation(exp.target_radius)
        truth = {k: jnp.asarray(float(v)) for k, v in ref_cfg.truth.items()}
        s_true, diag = eqx.filter_jit(Experiment.run)(exp, truth)
        if bool(diag["bad"]) or bool(diag["shortened"]):
            raise CalibrationError(f"the twin reference run at {ref_cfg.truth} did not complete "
                                   f"(neighbour overflow or step capacity); {diag}")
        write_reference(ref_path, obs0, eqx.filter_jit(Experiment.observe)(exp, s_true, obs0))
        logger.info(f"twin reference at {ref_cfg.truth} written to {ref_path}")
    elif ref_cfg.kind == "file" and not resume:
        src = ref_cfg.file
        src = src if os.path.isabs(src) else os.path.join(cfg.base_dir, src)
        read_reference(src)  # validate before copying
        with open(src, encoding="utf-8") as f, open(ref_path, "w", encoding="utf-8") as g:
            g.write(f.read())
    prob.obs, prob.ref = read_reference(ref_path)
    prob.rebuild(exp)
    return prob


def _compile(cfg: Calibration, opt, prob: _Problem, key0):
    """The step's compiled pieces, (evaluate, check, update).  evaluate(theta, it, estimator) -> (val, terms,
    pred, diag, grad) by reverse mode (``"autodiff"``) or the smoothed-loss estimator (``"smoothed"``);
    check(theta, it, grad) -> (reverse-mode, central-difference) directional derivatives along one random
    direction (``estimators.directional_check``) and whether both runs completed; update is the optimiser's step."""
    tf, loss = prob.tf, prob.loss
    n_dir = cfg.directions or len(tf.names)

    def scalar_loss(th):
        # the line search probes unprojected points: keep them in bounds, and make a run that
        # overflowed its capacities an infinitely bad point rather than a silent one
        val, (_, pred, diag) = loss(tf.project(th))
        broken = diag["bad"] | diag["shortened"] | pred["overflow"]
        return jnp.where(broken, jnp.inf, val)

    if cfg.optimizer == "adam":
        update = eqx.filter_jit(lambda g, st, th, v: opt.update(g, st, th))
    else:
        # one compiled update: the zoom line search calls the loss (and its gradient) inside
        update = eqx.filter_jit(lambda g, st, th, v: opt.update(g, st, th, value=v, grad=g, value_fn=scalar_loss))
    reverse = eqx.filter_jit(jax.value_and_grad(loss, has_aux=True))
    smoothed = eqx.filter_jit(estimators.value_and_grad(lambda th: loss(tf.project(th)), cfg.sigma, n_dir))
    probe = eqx.filter_jit(estimators.directional_check(lambda th: loss(tf.project(th)), cfg.check_sigma))

    def evaluate(theta, it, estimator):
        if estimator == "autodiff":
            (val, (terms, pred, diag)), grad = reverse(theta)
            return val, terms, pred, diag, grad
        (val, (terms, pred, diag)), grad, (_, (_, preds, diags)) = smoothed(theta, jax.random.fold_in(key0, it))
        # every perturbed run must have completed too
        diag = {k: jnp.any(diags[k]) for k in ("bad", "shortened")}
        pred = dict(pred, overflow=jnp.any(preds["overflow"]))
        return val, terms, pred, diag, grad

    def check(theta, it, grad):
        # a key of its own, so a check never reuses the smoothed estimator's directions
        ad, fd, (_, (_, preds, diags)) = probe(theta, grad, jax.random.fold_in(jax.random.fold_in(key0, it), 1))
        ok = not (bool(jnp.any(diags["bad"])) or bool(jnp.any(diags["shortened"])) or bool(jnp.any(preds["overflow"])))
        return float(ad), float(fd), ok

    return evaluate, check, update


def _resize_at(cfg: Calibration, prob: _Problem, theta, params: dict, it: int, key0, estimator: str) -> None:
    """The step or neighbour capacity was sized at other parameters: size it at ``params`` too (and at the
    smoothed estimator's perturbed points, any of which may have been the one that broke)."""
    prob.check.append({n: float(v) for n, v in params.items()})
    if estimator == "smoothed":
        n_dir = cfg.directions or len(prob.tf.names)
        u = estimators.directions(jax.random.fold_in(key0, it), len(prob.tf.names), n_dir)
        for th in estimators.points(theta, u, cfg.sigma)[1:]:
            prob.check.append({n: float(v) for n, v in prob.tf.to_params(prob.tf.project(th)).items()})
    prob.rebuild()


def _report(cfg: Calibration, prob: _Problem, rows: list, stop: str, out_dir: str) -> dict:
    """result.json and the figures; returns the result."""
    tf = prob.tf
    best_row = min(rows, key=lambda r: r["loss"])
    sizes = [{"particles": int(e.state.n), "steps": e.n_steps, "end_time_s": e.end_time}
             for e in ([m.experiment for m in prob.mem] if prob.law else [prob.exp])]
    result = {"version": __version__, "stop": stop, "iterations": len(rows),
              "final": rows[-1], "best": best_row, "best_loss": best_row["loss"],
              "truth": cfg.reference.truth if cfg.reference.kind == "twin" else None,
              "experiment": sizes if prob.law else sizes[0],  # law: one per member
              "params": {n: best_row[n] for n in tf.names}}
    if prob.law:
        result["published"] = _published(prob.raw_run, tf.names)
        result["law"] = _law_rows(prob.mem, cfg.reference, rows, best_row)
        result["qstar_source"] = prob.qstar_source
    with open(os.path.join(out_dir, "result.json"), "w", encoding="utf-8") as f:
        json.dump(result, f, indent=2)
    if prob.law:
        _plots(out_dir, rows, cfg, None, prob.obs, None, tf, None, published=result["published"])
        _law_plot(out_dir, result["law"], cfg.reference)
    else:
        _plots(out_dir, rows, cfg, prob.exp, prob.obs, prob.ref, tf,
               tf.to_theta({n: jnp.asarray(v) for n, v in result["params"].items()}))
    logger.info(f"done: {stop}; best (iteration {best_row['iteration']}, loss {best_row['loss']:.4e}) "
                f"{_fmt(result['params'])}")
    return result


def calibrate(cfg: Calibration | None, text: str, out_dir: str, *, resume: bool = False, progress: bool = True) -> dict:
    """Run the fit of a validated calibration config into ``out_dir`` (module docstring)."""
    cfg, text = _open(cfg, text, out_dir, resume)
    with log_to(os.path.join(out_dir, "calibrate.log"), echo=progress):
        jax.config.update("jax_enable_x64", True)
        logger.info(f"jaxsph {__version__} calibrate: {cfg.optimizer} ({cfg.gradient} gradients), "
                    f"{cfg.iterations} iterations, parameters {list(cfg.parameters)}, impact {cfg.run!r} "
                    f"to t = {cfg.end_time:g} s")
        prob = _problem(cfg, out_dir, resume)
        tf = prob.tf
        opt = _optimizer(cfg)
        key0 = jax.random.key(cfg.seed)
        compiled = _compile(cfg, opt, prob, key0)
        theta = tf.to_theta({n: jnp.asarray(float(p.start)) for n, p in cfg.parameters.items()})
        opt_state = opt.init(theta)
        it0 = 0
        best = jnp.asarray(jnp.inf)
        traj_path = os.path.join(out_dir, "trajectory.csv")
        ckpt = os.path.join(out_dir, "checkpoint.eqx")
        if resume:
            it0, theta, opt_state, best = _load_checkpoint(ckpt, theta, opt_state)
            rows = _read_rows(traj_path)[:it0]
            logger.info(f"resuming at iteration {it0} from {ckpt}")
        else:
            rows = []
        # "auto" starts with reverse mode and falls back for good once a check disagrees (adam only:
        # the line search of lbfgs needs exact gradients); a resumed fit keeps the estimator it had
        estimator = "smoothed" if cfg.gradient == "smoothed" or any(
            r.get("estimator") == "smoothed" for r in rows) else "autodiff"
        wall0 = time.perf_counter()
        stop = "iterations"
        def complete(result):
            _, _, pred, diag, _ = result
            return not (bool(diag["bad"]) or bool(diag["shortened"]) or bool(pred["overflow"]))

        def resized(compiled, result):
            # same physics: capacities only add no-op steps and padding; redo the iteration
            logger.info(f"  iteration {it}: the run at {_fmt(params)} exceeded the experiment's capacities; "
                        f"re-sizing it")
            _resize_at(cfg, prob, theta, params, it, key0, estimator)
            return _compile(cfg, opt, prob, key0)

        def left_range(result, compiled, grows):
            return CalibrationError(f"iteration {it}: the impact run at {_fmt(params)} did not complete "
                                    f"(neighbour capacity or step capacity exceeded): the parameters left the "
                                    f"range the experiment was sized for")

        def gradient_at(compiled):
            return grow_until_fits(lambda c: c[0](theta, it, estimator), compiled, fits=complete, grow=resized,
                                   limit=1, fail=left_range)

        for it in range(it0, cfg.iterations):
            params = tf.to_params(theta)
            (val, terms, pred, diag, grad), compiled, _ = gradient_at(compiled)
            checked = {"check_reverse": math.nan, "check_central": math.nan, "check_disagreement": math.nan}
            if estimator == "autodiff" and cfg.check_every and it % cfg.check_every == 0 and bool(
                    jnp.all(jnp.isfinite(grad))):
                ad, fd, ok = compiled[1](theta, it, grad)
                if not ok:
                    logger.info(f"  iteration {it}: gradient check skipped (a run of the check exceeded the "
                                f"experiment's capacities)")
                else:
                    rel = estimators.disagreement(ad, fd)
                    checked = {"check_reverse": ad, "check_central": fd, "check_disagreement": rel}
                    if not math.isfinite(rel) or rel > cfg.check_tolerance:
                        fall_back = cfg.gradient == "auto" and cfg.optimizer == "adam"
                        logger.warning(
                            f"  iteration {it}: the gradient check disagrees: along a random direction reverse "
                            f"mode gives dL/du = {ad:.4e}, the central difference of step check_sigma = "
                            f"{cfg.check_sigma:g} "
                            f"gives {fd:.4e} (disagreement {rel:.3g} > check_tolerance = {cfg.check_tolerance:g}); "
                            + ("falling back to the smoothed estimator for the rest of the fit"
                               if fall_back else "reverse mode is kept (gradient = \"autodiff\" or lbfgs): the fit "
                               "may follow noise; see the README's \"Where gradients stop meaning anything\""))
                        if fall_back:
                            estimator = "smoothed"
                            (val, terms, pred, diag, grad), compiled, _ = gradient_at(compiled)
            if not (bool(jnp.isfinite(val)) and bool(jnp.all(jnp.isfinite(grad)))):
                raise CalibrationError(f"iteration {it}: non-finite loss {float(val)!r} or gradient "
                                       f"{np.asarray(grad).tolist()} at {_fmt(params)}; the last saved iterate (if any) "
                                       f"is in {ckpt}")
            row = {"iteration": it, "loss": float(val), **{f"term_{k}": float(v) for k, v in terms.items()},
                   **{n: float(v) for n, v in params.items()},
                   **{f"grad_{n}": float(g) for n, g in zip(tf.names, grad)},  # d loss / d theta_n
                   "grad_norm": float(jnp.linalg.norm(grad)), "estimator": estimator, **checked,
                   "wall_s": time.perf_counter() - wall0}
            if prob.law:
                obs_name = cfg.reference.observable
                row.update({f"{obs_name}_{law_reference.term_name(m)}": float(v)
                            for m, v in zip(prob.mem, pred[obs_name])})
            rows.append(row)
            write_csv(traj_path, rows, list(rows[0]))
            logger.info(f"  iter {it:4d}  loss {float(val):.4e}  {_fmt(params)}  |grad| {row['grad_norm']:.3e}  "
                        f"wall {row['wall_s']:.1f} s")
            best = jnp.minimum(best, val)
            if float(val) < cfg.tolerance:
                stop = f"loss below tolerance {cfg.tolerance:g}"
                _save_checkpoint(ckpt, it, theta, opt_state, best)
                break
            updates, opt_state = compiled[2](grad, opt_state, theta, val)
            new = tf.project(optax.apply_updates(theta, updates))
            if not bool(jnp.all(jnp.isfinite(new))):
                raise CalibrationError(f"iteration {it}: the optimiser produced a non-finite step "
                                       f"{np.asarray(updates).tolist()}; the last saved iterate (if any) is in {ckpt}")
            theta = new
            if (it + 1) % cfg.checkpoint_every == 0:
                _save_checkpoint(ckpt, it + 1, theta, opt_state, best)
        return _report(cfg, prob, rows, stop, out_dir)


def _law_target_radius(raw: dict) -> float:
    t, _ = law_reference._bodies(raw)
    return float(t["radius"])


def _write_law_reference(path, mem, law):
    """law_reference.csv: the ensemble and the law's M_LR/M_tot per member (SI)."""
    write_csv(path, [[m.q_nominal, m.q, m.projectile_radius, m.qstar, law, m.target] for m in mem],
              ["q_nominal", "q", "projectile_radius_m", "qstar_J_per_kg", "law", "M_LR_over_M_tot"])


def _published(raw: dict, names) -> dict:
    """The material library's values (with their source) of the fitted parameters."""
    from jaxsph.materials import library as _materials

    t, _ = law_reference._bodies(raw)
    lib = _materials.library().get(t["material"], {})  # a material the config defines has no published values
    out = {}
    for n in names:
        group, key, unit, _ = PARAMETERS[n]
        table = lib.get({"eos": "eos"}.get(group, group), {})
        if key in table:
            out[n] = {"value": float(table[key]), "unit": unit,
                      "source": f"jaxsph material library, {t['material']}: {lib.get('source', '')}"}
            # the published alternatives the library records (e.g. Weibull fits of several papers)
            sets = {name: float(v[key]) for name, v in table.get("sets", {}).items() if key in v}
            if sets:
                out[n]["sets"] = sets
    return out


def _law_rows(mem, ref_cfg, rows, best_row) -> list:
    k = ref_cfg.observable
    return [{"q_nominal": m.q_nominal, "q": m.q, "projectile_radius_m": m.projectile_radius,
             "qstar_J_per_kg": m.qstar, "law": m.target,
             "start": rows[0].get(f"{k}_{law_reference.term_name(m)}"),
             "best": best_row.get(f"{k}_{law_reference.term_name(m)}")} for m in mem]


def _law_plot(out_dir, law_rows, ref_cfg):
    from jaxsph.plotting import pyplot, save_figure

    plt = pyplot()
    q = np.array([r["q"] for r in law_rows])
    qq = np.linspace(0.0, max(2.0, 1.2 * q.max()), 200)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(qq, np.clip(np.asarray(law_reference.LAWS[ref_cfg.law](qq)), 0, 1), "k-",
            label=law_reference.LAW_NAMES[ref_cfg.law])
    ax.plot(q, [r["start"] for r in law_rows], "rs", mfc="none", label="model, start")
    ax.plot(q, [r["best"] for r in law_rows], "bo", label="model, best fit")
    ax.set_xlabel("Q / Q*_D")
    ax.set_ylabel(f"M_LR / M_tot ({ref_cfg.observable})")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7)
    save_figure(fig, os.path.join(out_dir, "fit.png"))


def _fmt(params: dict) -> str:
    return ", ".join(f"{k} = {float(v):.5g}" for k, v in params.items())


def _read_rows(path):
    if not os.path.exists(path):
        return []
    with open(path, newline="", encoding="utf-8") as f:
        return [{k: (int(v) if k == "iteration" else v if k == "estimator" else float(v)) for k, v in r.items()}
                for r in csv.DictReader(f)]


def _plots(out_dir, rows, cfg, exp, obs, ref, tf, theta, published=None):
    from jaxsph.plotting import pyplot, save_figure

    plt = pyplot()
    it = [r["iteration"] for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.semilogy(it, [r["loss"] for r in rows], "k-", label="total")
    for k in rows[0]:
        if k.startswith("term_"):
            ax.semilogy(it, [r[k] for r in rows], "--", label=k[5:])
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.legend(fontsize=7)
    save_figure(fig, os.path.join(out_dir, "loss.png"))
    truth = cfg.reference.truth if cfg.reference.kind == "twin" else None
    names = tf.names
    fig, axes = plt.subplots(len(names), 1, figsize=(5, 2.2 * len(names)), squeeze=False)
    for ax, n in zip(axes[:, 0], names):
        ax.plot(it, [r[n] for r in rows], "b.-")
        if truth and n in truth:
            ax.axhline(float(truth[n]), color="r", ls="--", label="truth")
            ax.legend(fontsize=7)
        elif published and n in published:
            ax.axhline(float(published[n]["value"]), color="g", ls=":", label="published (library)")
            ax.legend(fontsize=7)
        ax.set_ylabel(f"{n} [{PARAMETERS[n][2] or '-'}]")
    axes[-1, 0].set_xlabel("iteration")
    save_figure(fig, os.path.join(out_dir, "parameters.png"))
    if exp is None:
        return
    s, _ = eqx.filter_jit(Experiment.run)(exp, tf.to_params(theta))
    pred = eqx.filter_jit(Experiment.observe)(exp, s, obs)
    keys = [k for k in ("sfd", "speeds", "damage") if k in ref]
    fig, axes = plt.subplots(1, max(len(keys), 1), figsize=(4 * max(len(keys), 1), 3.2), squeeze=False)
    for ax, k in zip(axes[0], keys):
        if k == "sfd":
            x = np.asarray(obs.sfd_diameters)
            ax.loglog(x, np.asarray(ref[k]) + 1e-3, "ko", label="reference")
            ax.loglog(x, np.asarray(pred[k]) + 1e-3, "b-", label="fit")
            ax.set_xlabel("D [m]")
            ax.set_ylabel("N(>D) (+1e-3)")
        else:
            e = np.asarray(obs.speed_edges if k == "speeds" else obs.damage_edges)
            c = 0.5 * (e[:-1] + e[1:]) if k == "damage" else np.sqrt(e[:-1] * e[1:])
            ax.plot(c, np.asarray(ref[k]), "ko", label="reference")
            ax.plot(c, np.asarray(pred[k]), "b-", label="fit")
            if k == "speeds":
                ax.set_xscale("log")
            ax.set_xlabel("speed [m/s]" if k == "speeds" else "damage D")
            ax.set_ylabel("mass fraction")
        ax.legend(fontsize=7)
    save_figure(fig, os.path.join(out_dir, "fit.png"))


__all__ = ["calibrate", "load", "loads", "read_reference", "write_reference", "make_loss", "make_transform",
           "CalibrationError", "Transform", "REFERENCE_COLUMNS", "REFERENCE_UNITS", "run_config"]
