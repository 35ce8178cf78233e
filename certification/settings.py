"""Typed study settings, presets (quick, paper) and YAML overrides."""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

from certification.errors import PinpointError
from certification.training import ConstrainedSettings, NnlfSettings
from controllers.closed_loop import ClosedLoopSettings
from controllers.expert import ExpertSettings
from controllers.policy import ImitationSettings
from landers.spec import canonical_lander_name


@dataclasses.dataclass
class DataSettings:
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


@dataclasses.dataclass
class CertificateSettings:
    xmc_test_samples: int = 100000
    """Independent X_MC test states for nnlf_mc_test (paper: 10^6 and more)."""
    p_satisfy: float = 0.999
    """Level II threshold on P(V_dot <= 0)."""
    adversarial_steps: int = 100
    """Projected gradient ascent steps before a 100 % fraction is reported."""
    seed: int = 12345


@dataclasses.dataclass
class MonteCarloSettings:
    landings: int = 200
    """Closed-loop landings from the initial-condition box (paper: 1,000)."""
    seed: int = 2024
    horizon_factor: float = 3.0
    """Simulate up to horizon_factor x the expert's t_f (at least min_horizon) [-]."""
    min_horizon: float = 10.0
    """Shortest simulated horizon [s]."""
    position_tolerance: float = 0.1
    """Landed: final |position| below this [m] ..."""
    velocity_tolerance: float = 0.1
    """... and final |velocity| below this [m/s] ..."""
    tilt_tolerance: float = 0.0873
    """... and (rigid body) final |phi| below this [rad] (5 deg), never beyond the 50 deg limit."""
    expert_fuel_landings: int = 1000
    """Solve the expert from the initial states of the first this-many landings for the
    fuel gap (0: none). The rest still count for the landed fraction and the closed-loop
    certificate; the report gives the gap's sample size and a 95 % interval on its median."""


@dataclasses.dataclass
class SosSettings:
    solver: str = "scs"
    """Open-source conic solver for the SDPs: scs or clarabel (Mosek is never used)."""
    surrogate_degree: int = 1
    """Degree of the least-squares polynomial surrogate of the policy around hover."""
    surrogate_radius: float = 0.5
    """Half-width of the fit box, as a fraction of the initial-condition box [-]."""
    multiplier_degree: int = 2
    """Degree of the S-procedure multiplier in the ROA program."""
    check_samples: int = 200000


@dataclasses.dataclass
class StudySettings:
    """Everything a study needs; recorded in RUN/settings.json."""

    preset: str = "quick"
    data: DataSettings = dataclasses.field(default_factory=DataSettings)
    imitation: ImitationSettings = dataclasses.field(default_factory=ImitationSettings)
    closed_loop: ClosedLoopSettings = dataclasses.field(default_factory=ClosedLoopSettings)
    nnlf: NnlfSettings = dataclasses.field(default_factory=NnlfSettings)
    constrained: ConstrainedSettings = dataclasses.field(default_factory=ConstrainedSettings)
    certificates: CertificateSettings = dataclasses.field(default_factory=CertificateSettings)
    monte_carlo: MonteCarloSettings = dataclasses.field(default_factory=MonteCarloSettings)
    sos: SosSettings = dataclasses.field(default_factory=SosSettings)

    def validate(self) -> None:
        checks = [
            ("data.trajectories", self.data.trajectories >= 3, "must be >= 3 (train, validation and test need one each)"),
            ("data.trajectories_by_lander", isinstance(self.data.trajectories_by_lander, dict),
             "must be a mapping from lander name to a count, e.g. {rigid-body: 360}"),
            ("data.terminal_trajectories", self.data.terminal_trajectories >= 0, "must be >= 0 (0: none)"),
            ("data.terminal_position_scale", 0 < self.data.terminal_position_scale <= 1, "must be in (0, 1]"),
            ("imitation.max_epochs", self.imitation.max_epochs >= 1, "must be >= 1"),
            ("imitation.batch_size", self.imitation.batch_size >= 1, "must be >= 1"),
            ("imitation.learning_rate", self.imitation.learning_rate > 0, "must be > 0"),
            ("nnlf.batch_size", self.nnlf.batch_size >= 1, "must be >= 1"),
            ("constrained.batch_size", self.constrained.batch_size >= 1, "must be >= 1"),
            ("constrained.rollout_weight", self.constrained.rollout_weight >= 0, "must be >= 0 (0: the paper's loss)"),
            ("constrained.rollout_batch_size", self.constrained.rollout_batch_size >= 1, "must be >= 1"),
            ("constrained.samples_per_episode", self.constrained.samples_per_episode >= self.constrained.batch_size,
             "must be >= constrained.batch_size"),
            ("certificates.xmc_test_samples", self.certificates.xmc_test_samples >= 1, "must be >= 1"),
            ("certificates.p_satisfy", 0 < self.certificates.p_satisfy < 1, "must be in (0, 1)"),
            ("monte_carlo.landings", self.monte_carlo.landings >= 1, "must be >= 1"),
            ("monte_carlo.expert_fuel_landings", self.monte_carlo.expert_fuel_landings >= 0, "must be >= 0 (0 skips the fuel gap)"),
            ("sos.solver", self.sos.solver in ("scs", "clarabel"), "must be 'scs' or 'clarabel'"),
        ]
        for field, ok, why in checks:
            if not ok:
                raise PinpointError(f"setting {field} {why}")
        for lander, count in self.data.trajectories_by_lander.items():
            try:
                canonical_lander_name(lander)
            except ValueError as err:
                raise PinpointError(f"setting data.trajectories_by_lander: {err}") from None
            if isinstance(count, bool) or not isinstance(count, int) or count < 3:
                raise PinpointError(f"setting data.trajectories_by_lander.{lander} must be an integer >= 3, got {count!r}")
        try:
            self.data.expert.validate()
        except ValueError as err:
            raise PinpointError(f"setting data.expert: {err}") from err
        try:
            self.closed_loop.validate()
        except ValueError as err:
            raise PinpointError(f"setting {err}") from err


def preset(name: str) -> StudySettings:
    """'quick': the embedded default (minutes on 2 cores); 'paper': the paper's sizes."""
    if name == "quick":
        s = StudySettings(preset="quick")
        s.data.trajectories = 180
        # Measured on the rigid body (same seeds): 180 -> 360 trajectories took NNLF step 1
        # on expert test pairs from 99.85 % to 99.94 % (three NNLF seeds: 99.91-99.95 %),
        # the clone's test MSE from 6.86 to 5.10 N^2 and its median fuel gap from 22 % to
        # 15 % before co-training. The point mass meets its targets at 180 with its 8x images.
        s.data.trajectories_by_lander = {"rigid-body": 360}
        s.data.terminal_trajectories = 60
        # IPOPT tol 1e-5 instead of 1e-8 halves a rigid-body solve (5.6 -> 2.8 s median on 6
        # states, 557 -> 306 iterations) with costs equal to 3e-7 relative; every solution
        # is still validated (defects, bounds, terminal error) as at the default.
        s.data.expert.tolerance = 1e-5
        # Epoch and episode counts, not the wall clock, end the quick stages (the minute caps
        # are only a safety net), so a quick run gives the same numbers on a busy machine.
        # The caps were 10 min; a point-mass cloning run sharing the cores with another
        # study reached that cap after 110 of its epochs (602 s) and gave different numbers
        # than a fresh clone that stopped by patience at epoch 144 (321 s).
        s.imitation.max_epochs = 250
        s.imitation.batch_size = 100
        s.imitation.max_minutes = 30.0
        s.nnlf.expert_steps = 800
        s.nnlf.policy_steps = 300
        s.nnlf.batch_size = 4000
        s.constrained.max_episodes = 200
        s.constrained.samples_per_episode = 20000
        s.constrained.batch_size = 4000
        s.constrained.validation_samples = 20000
        s.constrained.max_minutes = 30.0
        # Closed-loop refinement (controllers.closed_loop), measured on the rigid body with
        # the quick data (60 landings, one thread): median fuel gap 15.3 % after cloning ->
        # 3.5 % after 600 rollout steps; after co-training 21.5 % without the rollout term
        # (an experiment script), 1.9 % at weight 1 (X_MC 99.895 %, below the 99.9 %
        # target) and 2.2 % at weight 0.5 (X_MC 99.928 %). The point mass at weight 1: gap 1.77 -> 2.34 %, X_MC 99.991 ->
        # 99.984 %, closed-loop certificate 70.7 -> 79.2 %.
        s.closed_loop.steps = 600
        s.constrained.rollout_weight = 0.5
        s.certificates.xmc_test_samples = 100000
        s.monte_carlo.landings = 200
        s.monte_carlo.expert_fuel_landings = 60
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
        return s
    raise PinpointError(f"unknown preset {name!r}: choose quick or paper")


def apply_overrides(obj, data: dict, where: str = ""):
    """Writes a nested dict onto a dataclass, rejecting unknown fields by name."""
    if not isinstance(data, dict):
        raise PinpointError(f"config {where or 'root'}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(obj)}
    hints = typing.get_type_hints(type(obj))
    for key, value in data.items():
        path = f"{where}.{key}" if where else key
        if key not in fields:
            raise PinpointError(f"config: unknown setting {path!r}; known: {', '.join(sorted(fields))}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            apply_overrides(current, value, path)
            continue
        hint = hints.get(key)
        try:
            if hint in (int, float, str, bool):
                if hint is bool and not isinstance(value, bool):
                    raise TypeError
                if hint is int and (isinstance(value, bool) or float(value) != int(value)):
                    raise TypeError
                value = hint(value)
            elif isinstance(current, tuple):
                value = tuple(value)
        except (TypeError, ValueError):
            raise PinpointError(f"config: setting {path!r} must be {getattr(hint, '__name__', hint)}, got {value!r}") from None
        setattr(obj, key, value)
    return obj


def load_settings(preset_name: str, config: str | None = None) -> StudySettings:
    settings = preset(preset_name)
    if config:
        import yaml

        path = Path(config)
        if not path.exists():
            raise PinpointError(f"--config {config}: no such file")
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as err:
            raise PinpointError(f"--config {config}: not valid YAML ({str(err).splitlines()[0]})") from err
        data.pop("preset", None)
        section = data.get("data") if isinstance(data.get("data"), dict) else {}
        if "trajectories" in section and "trajectories_by_lander" not in section:
            # "trajectories: N" in a config means N for every lander.
            settings.data.trajectories_by_lander = {}
        apply_overrides(settings, data)
    settings.validate()
    return settings


def to_dict(settings) -> dict:
    return dataclasses.asdict(settings)
