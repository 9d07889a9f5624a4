"""Streaming estimators for use inside a control loop.

Viscosity (paper 000)::

    from bayesense.api import ViscosityEstimator
    est = ViscosityEstimator()              # default sensor model, prior N(1.5, 1.0) on log10 cSt
    action = est.next_action()              # (frequency_hz, angle_deg); step 1 is (0.5, 0)
    ... shake, record, compute the 11-D feature y ...
    estimate = est.update(action, y)        # mean, variance, timing

Soft robot (paper 001)::

    from bayesense.api import SoftRobotEstimator
    est = SoftRobotEstimator(method="gpr-ekf")
    estimate = est.step(pressure_kpa, sensor_v)   # angle mean [deg], variance, timing

Both are thin stateful shells over the library's pure filter steps.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch

from .errors import ShapeError
from .gaussian import as_tensor, check_finite


@dataclass(frozen=True)
class Estimate:
    """A belief summary after one step.

    Attributes:
        mean: posterior mean (log10 cSt for viscosity, degrees for the soft robot).
        variance: posterior variance (same units squared).
        step: 1-based step count. update_ms: time the update took. select_ms: time the last
            action selection took (viscosity; 0 otherwise). prepare_ms: time spent, after the
            selection, on the update's part that depends on the action only (viscosity, when the
            update used it; 0 otherwise): ``update_ms`` is then only what followed the observation.
    """

    mean: float
    variance: float
    step: int
    update_ms: float
    select_ms: float = 0.0
    prepare_ms: float = 0.0

    @property
    def sd(self) -> float:
        return math.sqrt(self.variance)

    def interval95(self) -> tuple[float, float]:
        return (self.mean - 1.959964 * self.sd, self.mean + 1.959964 * self.sd)


class ViscosityEstimator:
    """Sequential active estimation of θ = log10 viscosity [cSt].

    Args:
        model: a sensor-model path, a loaded :class:`bayesense.models.GP`, or None (default model).
        prior: ``(mean, variance)`` of θ. strategy: "active", "random", "grid" or "frequency".
        steps: planned run length (used by the grid and frequency strategies).
        time_cap_s: wall-clock cap of the active search. seed: seeds the random strategy.
    """

    def __init__(self, model=None, prior=(1.5, 1.0), strategy: str = "active", steps: int = 20,
                 time_cap_s: float = 0.5, seed: int = 0):
        from .active import check_strategy_name, make_strategy
        from .experiments import viscosity as V
        from .experiments.viscosity_noise import RunBelief
        from .models import GP

        pm, pv = V._check_prior(prior)  # options first: loading the default model may train it
        steps = V._check_steps(steps)
        check_strategy_name(strategy)
        seed = V.check_seed(seed)
        self.gp = model if isinstance(model, GP) else V.load_sensor_model(model)
        V._check_model(self.gp)
        self.box = V.model_box(self.gp)
        self._run = RunBelief(self.gp, (pm, pv))
        self._strategy = make_strategy(strategy, self.box, V.model_first_action(self.gp), steps, gp=self.gp,
                                       **({"time_cap_s": time_cap_s, "objective_factory": lambda _b: self._run.objective()}
                                          if strategy == "active" else {}))
        self._gen = torch.Generator().manual_seed(seed)
        self.step_count = 0
        self._last_select_ms = 0.0
        self._last_prepare_ms = 0.0

    @property
    def belief(self):
        """The current belief over θ, a :class:`~bayesense.gaussian.Gaussian` of one dim: a copy,
        which later updates leave as it is."""
        return self._run.theta

    def next_action(self) -> tuple[float, float]:
        """The next action ``(frequency_hz, angle_deg)`` for the current belief.

        It also prepares the update for that action (:meth:`RunBelief.prepare
        <bayesense.experiments.viscosity_noise.RunBelief.prepare>`), so that :meth:`update` with
        this action only does the part that needs the observation: the rest runs here, before the
        robot shakes and records. An update with another action does the whole update.
        """
        from .errors import BayesenseError

        sel = self._strategy.select(self.step_count + 1, self.belief, self._gen)
        self._last_select_ms = sel.select_ms
        x = torch.as_tensor(sel.action, dtype=torch.float64).detach().reshape(-1)
        t0 = time.perf_counter()
        try:
            self._run.prepare(x)
        except BayesenseError:  # the update will do all of it, and say what was wrong
            pass
        self._last_prepare_ms = (time.perf_counter() - t0) * 1e3
        return float(x[0]), float(x[1])

    def update(self, action, observation) -> Estimate:
        """Condition the belief on the 11-D feature ``observation`` recorded under ``action``.

        Everything is checked before the belief changes: a refused update leaves it as it was.

        Raises:
            ShapeError: not 2 action values or not E observation values. NonFiniteError: NaN/inf.
            OutOfDomainError: an action outside the model's box, or an observation that is not
                normalized band powers (:func:`bayesense.experiments.viscosity.check_band_powers`).

        Warns:
            ExtrapolationWarning: the belief's mean left the θ range the rig and model cover
            (:func:`bayesense.experiments.viscosity.warn_if_outside_domain`).
        """
        from .experiments import viscosity as V

        a = as_tensor(action, name="action").detach()
        if a.shape not in ((2,), (1, 2)):
            raise ShapeError(f"action must be 2 values (frequency_hz, angle_deg), shape (2,) or (1, 2), got shape "
                             f"{tuple(a.shape)}")
        x = self.box.validate(a.reshape(-1))
        y = as_tensor(observation, name="observation").detach()
        E = self.gp.output_dim
        if y.shape not in ((E,), (1, E)):
            raise ShapeError(f"observation must be {E} values, shape ({E},) or (1, {E}), got shape {tuple(y.shape)}")
        y = check_finite(y.reshape(-1), "observation")
        y = V.model_observation(self.gp, y.numpy(), x.numpy())
        t0 = time.perf_counter()
        self._run.update(x, y)
        ms = (time.perf_counter() - t0) * 1e3
        belief = self._run.theta
        prepare_ms = self._last_prepare_ms if self._run.used_prepared else 0.0
        self._last_prepare_ms = 0.0
        self.step_count += 1
        est = Estimate(float(belief.mean[0]), float(belief.cov[0, 0]), self.step_count, ms,
                       self._last_select_ms, prepare_ms)
        V.warn_if_outside_domain(est.mean, est.step)
        return est


class SoftRobotEstimator:
    """Streaming bending-angle estimation for the PneuNet actuator, one call per 25 Hz sample.

    Args:
        method: one of ``polyfit ss-ekf rnn gpr-dbn gpr-ekf vai-pf`` (default GPR+EKF).
        models: a model folder, loaded :class:`~bayesense.experiments.softrobot.SoftRobotModels`,
            or None (the default models).
        seed: random stream of the particle filter (vai-pf).
    """

    def __init__(self, method: str = "gpr-ekf", models=None, seed: int = 0):
        from .checks import check_seed, real_scalar
        from .errors import ConfigError
        from .experiments import softrobot as S

        if not isinstance(method, str) or method not in S.METHODS:  # options first: loading may train
            raise ConfigError(f"unknown method {method!r}; choose from {', '.join(S.METHODS)}")
        seed = check_seed(seed)
        self.models = models if isinstance(models, S.SoftRobotModels) else S.load_models(models)
        self.method = method
        self._stream = S.make_estimator(method, self.models, seed=seed).stream()
        self._range = self.models.pressure_range_kpa
        self._sensor = self.models.sensor_domain_v
        self._to_float = real_scalar  # the slow path of step (a Python float skips it)
        self.step_count = 0

    def step(self, pressure_kpa: float, sensor_v: float) -> Estimate:
        """Consume the nominal pressure u_t [kPa] and sensor voltage y_t [V]; return the angle estimate [deg].

        Both are checked before the filter moves: a refused step leaves the estimator as it was.

        Raises:
            OutOfDomainError: not a real number (None, a string, a bool, complex), a pressure
                outside the models' trained range, or a voltage outside the models'
                ``sensor_domain_v`` (the training range widened by its span on each side).
            ShapeError: an array that is not a single value.
            NonFiniteError: NaN/inf.

        Warns:
            NumericalWarning: vai-pf only, when the particle weights collapse onto about one particle
            (an implausible reading); that step is a regularized one (Musso, Oudjane & Le Gland 2001),
            so the variance stays > 0.

        The estimate's ``variance`` is NaN for ``polyfit`` and ``rnn``, which give no uncertainty
        (their ``sd`` and ``interval95()`` are NaN too); see ``softrobot.PROBABILISTIC``.
        """
        u = pressure_kpa if type(pressure_kpa) is float else self._to_float(pressure_kpa, "pressure_kpa")
        y = sensor_v if type(sensor_v) is float else self._to_float(sensor_v, "sensor_v")
        if not (math.isfinite(u) and math.isfinite(y)):
            from .errors import NonFiniteError

            raise NonFiniteError(f"pressure and sensor must be finite; got pressure={u}, sensor={y}")
        lo, hi = self._range
        if not lo <= u <= hi:
            from .errors import OutOfDomainError

            raise OutOfDomainError(f"pressure {u:g} kPa is outside the trained range [{lo:g}, {hi:g}] kPa")
        if self._sensor is not None and not self._sensor[0] <= y <= self._sensor[1]:
            from .errors import OutOfDomainError
            from .experiments.softrobot_estimators import sensor_domain_message

            raise OutOfDomainError(f"sensor {sensor_domain_message(y, self._sensor)}")
        t0 = time.perf_counter()
        m, v = self._stream.step(u, y)
        ms = (time.perf_counter() - t0) * 1e3
        self.step_count += 1
        return Estimate(float(m), float("nan") if v is None else float(v), self.step_count, ms)
