"""Typed study settings, the presets (quick, paper) and their one override path.

A study's settings are dataclasses from the domain packages gathered in
:class:`StudySettings`. Every override, from a ``--config`` YAML file or from a run
folder's ``settings.json``, goes through :func:`apply_overrides`, which checks each
key and type by name; then :meth:`StudySettings.validate` checks every value.
"""

from __future__ import annotations

import copy
import dataclasses
import typing
from pathlib import Path

from certification.certificates import CertificateSettings
from certification.monte_carlo import MonteCarloSettings
from certification.nnlf_training import ConstrainedSettings, LocalDecaySettings, NnlfSettings, PolishSettings
from certification.sos import SosSettings
from certification.verification import CANDIDATES, ReachSettings, VerificationSettings
from controllers.cloning import ImitationSettings
from controllers.expert import ExpertSettings
from controllers.refinement import RefinementSettings
from controllers.terminal_law import TerminalLawSettings
from controllers.training_loop import DEVICES
from landers.errors import InputError, raise_first_bad
from landers.spec import canonical_lander_name

PRESETS = ("quick", "paper")


@dataclasses.dataclass
class DataSettings:
    """The expert campaigns of a study (YAML section ``data``)."""

    trajectories: int = 90
    """Expert trajectories (paper: 90,000)."""
    trajectories_by_lander: dict = dataclasses.field(default_factory=dict)
    """Per-lander overrides of ``trajectories``, e.g. {"rigid-body": 360}: the rigid
    body has one symmetry image where the point mass has seven, and needs the data. A
    config that sets ``trajectories`` without this field clears the preset's overrides."""
    seed: int = 0
    expert: ExpertSettings = dataclasses.field(default_factory=ExpertSettings)
    terminal_trajectories: int = 0
    """Extra expert trajectories from near the target (beyond the paper): initial positions
    from the box scaled by terminal_position_scale, split 4 : 1 into train and validation
    only (the test split stays the paper's box). They teach the policy the last metres,
    where a clone of box-only data creeps in slowly and burns hover fuel."""
    terminal_position_scale: float = 0.1
    """Position scale of the terminal campaign's box [-]."""

    def trajectories_for(self, lander: str) -> int:
        """The box campaign's size for ``lander`` (the override, else ``trajectories``)."""
        by = {canonical_lander_name(k): v for k, v in self.trajectories_by_lander.items()}
        return int(by.get(canonical_lander_name(lander), self.trajectories))

    def validate(self) -> None:
        raise_first_bad("data", self, [
            ("trajectories", self.trajectories >= 3, "must be >= 3 (train, validation and test need one each)"),
            ("trajectories_by_lander", isinstance(self.trajectories_by_lander, dict),
             "must be a mapping from lander name to a count, e.g. {rigid-body: 360}"),
            ("terminal_trajectories", self.terminal_trajectories >= 0, "must be >= 0 (0: none)"),
            ("terminal_position_scale", 0 < self.terminal_position_scale <= 1, "must be in (0, 1]"),
        ])
        for lander, count in self.trajectories_by_lander.items():
            try:
                canonical_lander_name(lander)
            except InputError as err:
                raise InputError(f"setting data.trajectories_by_lander: {err}") from None
            if isinstance(count, bool) or not isinstance(count, int) or count < 3:
                raise InputError(f"setting data.trajectories_by_lander.{lander} must be an integer >= 3, got {count!r}")
        self.expert.validate("data.expert")


@dataclasses.dataclass
class StudySettings:
    """Everything a study needs; recorded in RUN/settings.json."""

    preset: str = "quick"
    device: str = "cpu"
    """Where the torch stages run: "cpu" or "cuda" (``--device``). Not part of any stage's
    key: a run may resume on the other device, and its numbers then differ by rounding."""
    data: DataSettings = dataclasses.field(default_factory=DataSettings)
    imitation: ImitationSettings = dataclasses.field(default_factory=ImitationSettings)
    refinement: RefinementSettings = dataclasses.field(default_factory=RefinementSettings)
    nnlf: NnlfSettings = dataclasses.field(default_factory=NnlfSettings)
    constrained: ConstrainedSettings = dataclasses.field(default_factory=ConstrainedSettings)
    local_decay: LocalDecaySettings = dataclasses.field(default_factory=LocalDecaySettings)
    polish: PolishSettings = dataclasses.field(default_factory=PolishSettings)
    terminal_law: TerminalLawSettings = dataclasses.field(default_factory=TerminalLawSettings)
    """The LQR law every policy stage imitates near the target (controllers.terminal_law;
    box_multiple 0: off)."""
    certificates: CertificateSettings = dataclasses.field(default_factory=CertificateSettings)
    monte_carlo: MonteCarloSettings = dataclasses.field(default_factory=MonteCarloSettings)
    sos: SosSettings = dataclasses.field(default_factory=SosSettings)
    verification: VerificationSettings = dataclasses.field(default_factory=VerificationSettings)
    reach: ReachSettings = dataclasses.field(default_factory=ReachSettings)
    by_lander: dict = dataclasses.field(default_factory=dict)
    """Per-lander overrides, in the same shape as the settings, e.g.
    {"rigid-body": {"local_decay": {"learning_rate": 1e-4}}}; stages see
    for_lander(name), the settings with that lander's overrides applied."""

    def for_lander(self, lander: str) -> "StudySettings":
        """These settings with ``by_lander[lander]`` applied (through apply_overrides)."""
        name = canonical_lander_name(lander)
        overrides = {canonical_lander_name(k): v for k, v in self.by_lander.items()}.get(name)
        if not overrides:
            return self
        out = copy.deepcopy(self)
        apply_overrides(out, overrides, f"by_lander.{name}")
        out.by_lander = {}
        out.validate()
        return out

    def nnlf_step1_beside_refinement(self, threads: int) -> bool:
        """Whether NNLF step 1 runs in a background process beside the refinement, for a
        lander's process with ``threads`` torch threads: on the CPU, when the refinement
        runs and leaves one of them idle (its rollouts use refinement.rollout_threads)."""
        return self.device == "cpu" and self.refinement.steps > 0 and threads > self.refinement.rollout_threads

    def nnlf_step1_beside_cloning(self, threads: int) -> bool:
        """Whether NNLF step 1 runs in a background process beside the cloning, for a
        lander's process with ``threads`` torch threads: on the CPU, when no refinement
        runs (so none has a core to spare) and there are at least two threads. The
        cloning then runs on ``threads - 1`` of them: its small batches gain little from
        a second thread (benchmarks/training_steps.py), where step 1's gain much."""
        return self.device == "cpu" and self.refinement.steps == 0 and threads >= 2

    def validate(self) -> None:
        """Raises InputError naming the first bad setting (section.field)."""
        if self.preset not in PRESETS:
            raise InputError(f"setting preset must be one of {', '.join(PRESETS)}, got {self.preset!r}")
        if self.device not in DEVICES:
            raise InputError(f"setting device must be one of {', '.join(DEVICES)}, got {self.device!r}")
        for f in dataclasses.fields(self):
            section = getattr(self, f.name)
            if dataclasses.is_dataclass(section):
                section.validate()
        for lander, overrides in self.by_lander.items():
            canonical_lander_name(lander)
            if not isinstance(overrides, dict) or "by_lander" in overrides or "preset" in overrides:
                raise InputError(f"setting by_lander.{lander} must be a mapping of settings sections")


def preset(name: str) -> StudySettings:
    """'quick': the embedded default (minutes on 2 cores); 'paper': the paper's sizes.

    The README explains each quick-preset choice with what it measured."""
    if name == "quick":
        s = StudySettings(preset="quick")
        # The point mass: 1,080 box trajectories (seven symmetry images each), cloned in 42
        # epochs, the optimiser steps of 250 epochs of 180 (its override below). Its clone
        # of the larger set lands on less fuel, and the exact-Hessian expert solves it in
        # well under a minute on 2 workers.
        s.data.trajectories = 1080
        s.data.trajectories_by_lander = {"rigid-body": 360}  # one symmetry image, not seven
        s.data.terminal_trajectories = 60
        s.data.expert.tolerance = 1e-5  # every solution is still validated as at 1e-8
        # Epoch and episode counts, not the wall clock, end the quick stages (the minute
        # caps are only a safety net), so a quick run gives the same numbers on a busy machine.
        s.imitation.max_epochs = 250
        # Batches of 1000 at 3x the authors' step size: the validation MSE of batches of 100
        # in a fraction of the time.
        s.imitation.batch_size = 1000
        s.imitation.learning_rate = 3e-3
        s.imitation.max_minutes = 30.0
        s.nnlf.expert_steps = 800
        s.nnlf.policy_steps = 300
        s.nnlf.batch_size = 4000
        # The point mass: 70 episodes. Its validation share with V_dot <= 0 has flattened
        # by then, and at three seeds 70 met the sampled targets that 100 met at two (the
        # local decay after it does the rest). The rigid body keeps 200 (below).
        s.constrained.max_episodes = 70
        s.constrained.samples_per_episode = 20000
        s.constrained.batch_size = 4000
        s.constrained.validation_samples = 20000
        s.constrained.validation_pairs = 20000  # MSE_val on as many validation pairs
        s.constrained.max_minutes = 30.0
        s.refinement.steps = 600
        # RK4 at 0.08 s halves the rollouts' cost (they are most of the refinement and the
        # co-training); the Monte Carlo in Drake's Simulator judges the result.
        s.refinement.time_step = 0.08
        s.constrained.rollout_weight = 0.5
        # The point mass's local decay runs 600 steps. Nothing in the stage depends on the
        # step count, so these are the first 600 steps of a longer run.
        s.local_decay.steps = 600
        s.local_decay.rollouts = 1024
        s.local_decay.rollout_share = 0.45
        s.local_decay.near_target_share = 0.25
        # A fifth of each local-decay batch from the rollout states where the penalty is
        # active: fewer closed-loop violations on the same landings.
        s.local_decay.hard_share = 0.2
        # The rigid body: its rollouts keep RK4 at 0.04 s and its co-training 200 episodes
        # (a coarser step and fewer episodes cost it the fuel target).
        # Its NNLF divides the translational velocities by the verifier's domain D, not by
        # the initial box: the landings' fast first seconds otherwise saturate its first
        # layer. NNLF seed 1 (seed 0 missed step 1's target under this scaling).
        # Its local decay gives up X_MC margin fast, so it runs a smaller step than the
        # point mass's and mines its hard states in an X_MC draw too; half of each batch
        # comes from those hard states. Its best weights come near the end of the steps it
        # runs. It validates and mines every 100 steps.
        # Its policy then gets a polish with that NNLF frozen: 400 steps on the V_dot
        # penalty at its own closed-loop states (a state every 0.02 s), anchored to the
        # co-trained outputs (docs/training.md). Its seed draws the pools; the closed-loop
        # count it reaches varies with it.
        # Its NNLF decays slowly near the target, so the verifier starts its first shell at
        # 1/256 of the tolerance bound (at 1/16 the shell does not close in the budget).
        # Its SOS quartic (a candidate when verification.candidates names it) is solved by
        # CSDP, as in the paper preset (benchmarks/sos_quartic.py).
        s.by_lander = {"rigid-body": {"nnlf": {"input_scale": "domain_velocities", "seed": 1},
                                      "local_decay": {"learning_rate": 2e-4, "rollout_share": 0.2,
                                                      "near_target_share": 0.15, "steps": 2000,
                                                      "hard_share": 0.5, "hard_xmc_states": 100000,
                                                      "validation_every": 100},
                                      "polish": {"steps": 400, "seed": 3},
                                      "refinement": {"time_step": 0.04},
                                      "constrained": {"max_episodes": 200},
                                      "verification": {"inner_level_fraction": 1.0 / 256.0,
                                                       "budget_minutes": 2.0, "quartic_solver": "csdp"}}}
        # The point mass skips the rollout refinement and carries a light rollout term in
        # its co-training: with 1,080 trajectories its clone already lands on the expert's
        # fuel, and the refinement cost fuel; without any rollout term the co-training
        # gives up the closed-loop V_dot target. At the lighter term (0.1) the co-training
        # keeps more of the clone's fuel and leaves more closed-loop V_dot > 0 states,
        # which the polish (400 steps, anchored to the co-trained outputs) then removes.
        # Measured in docs/training.md's table and at three seeds (docs/benchmarks.md).
        s.by_lander["point-mass"] = {"imitation": {"max_epochs": 42}, "refinement": {"steps": 0},
                                     "constrained": {"rollout_weight": 0.1}, "polish": {"steps": 400}}
        s.certificates.xmc_test_samples = 100000
        s.monte_carlo.landings = 200
        # A minute and a half of branch and bound for the point mass, shared by the
        # candidates (docs/verification.md). A round the budget cuts short still proves the
        # least level left in its queue, so a shorter budget gives a smaller proved level,
        # not an unsound one (at one minute the Lyapunov-equation quadratic's first shell
        # did not close); benchmarks/certified_landing.py runs the long budgets. The rigid
        # body keeps two minutes (above): its NNLF needs them to close its first shell at
        # one thread.
        s.verification.budget_minutes = 1.5
        # One train-and-prove round of the reach certificate (its counterexample-guided
        # rounds run in benchmarks/reach.py and the paper preset).
        s.reach.rounds = 1
        # The budget counts boxes, not seconds, so that two runs prove the same levels.
        # The rate is chosen so that the NNLF's share takes about its minutes of wall time
        # on this machine kind's two cores (benchmarks/verification.py measures the
        # rates; the quadratics' boxes are cheaper and finish sooner); wall time only
        # guards (verification.wall_guard_factor).
        s.verification.boxes_per_minute = 60000
        # The cross-check of each proved set on 250,000 states (the default: 10^6, whose
        # check of the NNLF runs past the budget here). A sampled check of a proof, not
        # part of it.
        s.verification.check_samples = 250_000
        # The fuel gap over every landing: 60 take the expert from the dataset's test split,
        # the other 140 (seeded draws) solve it in the background while the policy trains.
        s.monte_carlo.expert_fuel_landings = 200
        s.monte_carlo.reference_landings = 60
        return s
    if name == "paper":
        s = StudySettings(preset="paper")
        s.data.trajectories = 90000
        s.imitation.max_epochs = 10000
        s.imitation.max_minutes = 24 * 60
        s.nnlf.expert_steps = 20000
        s.nnlf.policy_steps = 20000
        s.constrained.max_episodes = 1000
        s.constrained.max_minutes = 7 * 24 * 60
        s.certificates.xmc_test_samples = 10_000_000
        s.certificates.p_satisfy = 0.99999
        s.monte_carlo.landings = 1000
        s.verification.budget_minutes = 240.0
        s.verification.candidates = CANDIDATES  # the SOS quartic too
        # The rigid body's quartic program has an 84-row Gram block, where Clarabel takes
        # tens of seconds an iteration and CSDP minutes in all (benchmarks/sos_quartic.py).
        s.by_lander = {"rigid-body": {"verification": {"quartic_solver": "csdp"}}}
        s.reach.max_boxes = 2_000_000
        s.reach.rounds = 4
        s.reach.starts = 8192
        s.reach.epochs = 4000
        s.reach.step = 0.02
        return s
    raise InputError(f"unknown preset {name!r}: choose one of {', '.join(PRESETS)}")


def _coerce(value, hint, current, path: str):
    """``value`` as the field's type, or InputError naming ``path``."""
    origin = typing.get_origin(hint)
    try:
        if hint is bool:
            if not isinstance(value, bool):
                raise TypeError
            return value
        if hint is int:
            if isinstance(value, bool) or float(value) != int(value):
                raise TypeError
            return int(value)
        if hint is float:
            if isinstance(value, bool):
                raise TypeError
            return float(value)
        if hint is str:
            if not isinstance(value, str):
                raise TypeError
            return value
        if hint is tuple or origin is tuple or isinstance(current, tuple):
            if isinstance(value, (str, bytes, dict)):
                raise TypeError
            return tuple(value)
        if hint is dict or origin is dict or isinstance(current, dict):
            if not isinstance(value, dict):
                raise TypeError
            return dict(value)
    except (TypeError, ValueError):
        name = getattr(hint, "__name__", None) or type(current).__name__
        raise InputError(f"config: setting {path!r} must be {name}, got {value!r}") from None
    return value


def apply_overrides(obj, data: dict, where: str = ""):
    """Writes a nested dict onto a settings dataclass, rejecting unknown fields and
    values of the wrong type by name. The one path for YAML files and settings.json."""
    if not isinstance(data, dict):
        raise InputError(f"config {where or 'root'}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(obj)}
    hints = typing.get_type_hints(type(obj))
    for key, value in data.items():
        path = f"{where}.{key}" if where else key
        if key not in fields:
            raise InputError(f"config: unknown setting {path!r}; known: {', '.join(sorted(fields))}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            apply_overrides(current, value, path)
            continue
        setattr(obj, key, _coerce(value, hints.get(key), current, path))
    return obj


def load_settings(preset_name: str, config: str | None = None) -> StudySettings:
    """The preset, with the YAML file ``config`` (if any) applied, validated."""
    settings = preset(preset_name)
    if config:
        import yaml

        path = Path(config)
        if not path.exists():
            raise InputError(f"--config {config}: no such file")
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as err:
            raise InputError(f"--config {config}: not valid YAML ({str(err).splitlines()[0]})") from None
        if not isinstance(data, dict):
            raise InputError(f"--config {config}: expected a mapping of sections, got {type(data).__name__}")
        data.pop("preset", None)
        section = data.get("data") if isinstance(data.get("data"), dict) else {}
        if "trajectories" in section and "trajectories_by_lander" not in section:
            # "trajectories: N" in a config means N for every lander.
            settings.data.trajectories_by_lander = {}
        config_by_lander = data.pop("by_lander", None)
        _drop_preset_lander_values(settings, data)
        apply_overrides(settings, data)
        if config_by_lander is not None:
            _merge_by_lander(settings, config_by_lander)
    settings.validate()
    return settings


def _drop_preset_lander_values(settings: StudySettings, data: dict) -> None:
    """A config's ``section.field`` is meant for every lander: the preset's per-lander
    value of that field (``by_lander``) gives way to it. A config's own ``by_lander``
    applies after this, so it can still set one lander apart."""
    for lander, overrides in list(settings.by_lander.items()):
        kept = {}
        for name, fields in overrides.items():
            given = data.get(name)
            if isinstance(given, dict) and isinstance(fields, dict):
                fields = {k: v for k, v in fields.items() if k not in given}
            elif name in data:
                fields = {}
            if fields:
                kept[name] = fields
        if kept:
            settings.by_lander[lander] = kept
        else:
            del settings.by_lander[lander]


def _merge_by_lander(settings: StudySettings, given) -> None:
    """A config's ``by_lander`` merged field by field into the preset's, so that setting
    one field for a lander keeps the preset's other values for it."""
    if not isinstance(given, dict):
        raise InputError(f"config: setting 'by_lander' must be a mapping of landers, got {given!r}")
    merged = {canonical_lander_name(k): copy.deepcopy(v) for k, v in settings.by_lander.items()}
    for lander, overrides in given.items():
        name = canonical_lander_name(lander)
        if not isinstance(overrides, dict):
            raise InputError(f"setting by_lander.{lander} must be a mapping of settings sections")
        target = merged.setdefault(name, {})
        for section, fields in overrides.items():
            if isinstance(fields, dict) and isinstance(target.get(section), dict):
                target[section] = {**target[section], **fields}
            else:
                target[section] = copy.deepcopy(fields)
    settings.by_lander = merged


def settings_from_record(record: dict) -> StudySettings:
    """The StudySettings stored in a run folder's settings.json ({"settings": ...})."""
    data = dict(record.get("settings", {}))
    if "closed_loop" in data and "refinement" not in data:  # runs written before the rename
        data["refinement"] = data.pop("closed_loop")
    settings = preset(data.pop("preset", "quick"))
    apply_overrides(settings, data)
    settings.validate()
    return settings


def to_dict(settings) -> dict:
    return dataclasses.asdict(settings)
