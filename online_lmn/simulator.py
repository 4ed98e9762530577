"""Two-track vehicle simulator that makes drives of the seed paper's kind (its Volvo V70 data is not ours).

The model is the paper's eq. 14, a planar two-track (four-wheel) model with states (vx, vy, r) in ISO 8855 body
axes (x forward, y left, z up; positive r and ay in a left turn)::

    m (dvx/dt - r vy) = sum_w Fx_body,w - C_A vx^2 - f_r m g            (longitudinal)
    m (dvy/dt + r vx) = sum_w Fy_body,w                                  (lateral)
    I_z dr/dt         = sum_w (x_w Fy_body,w - y_w Fx_body,w)             (yaw)

with body forces of the front wheels rotated by the road-wheel angle delta. Tyres are Pacejka "magic formula"
curves scaled by the friction coefficient mu (longitudinal force from slip ratio, lateral force from slip angle),
combined by a friction ellipse (the lateral force shrinks as the longitudinal force uses up the friction budget).
Front-wheel drive (the default car): the inputs are the two front slips and the steering angle; rear slips are
zero, as the paper's data set was built (rear wheels taken as slip-free). The second car (:data:`VEHICLES`
``"rwd"``) is a different vehicle on purpose, for checks the default data cannot make: lighter, shorter, with
other tyres, rear-wheel drive, braking on both axles.

A "driver" makes smooth inputs: a speed controller with an actuator lag produces the front slips from a random
smooth target speed, plus independent left/right slip fluctuations (road, differential); the steering angle is
band-limited noise with lane changes and curves. Integration is RK4 at 100 Hz; the outputs are sampled at 10 Hz
and measured with Gaussian sensor noise of known standard deviation (:data:`NOISE_STD`).

Everything is deterministic given ``seed``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass


import numpy as np
import pandas as pd

from .exceptions import ConfigurationError
from .schema import SAMPLE_PERIOD

__all__ = ["VehicleParameters", "NOISE_STD", "SCENARIOS", "VEHICLES", "simulate", "sensor_noise", "vehicle_variant",
           "TS", "REVISION"]

TS = SAMPLE_PERIOD
"""Sample period of the produced data, s (10 Hz): the schema's."""

SUBSTEPS = 10

REVISION = 2
"""Bumped whenever a drive of the same arguments changes (a cache of simulated drives keys on it). 2: in the drift
scenario the driver slows for curves to keep within 80 % of the grip, and a rear-wheel-drive car's stability
control cuts the drive while it slides: revision 1's rear-wheel-drive car spun on the wet road (vx < 0)."""
"""RK4 steps per sample: 100 Hz integration."""

G = 9.81

NOISE_STD = {"vx": 0.01, "ay": 0.05, "yaw_rate": 0.002}
"""Standard deviation of the sensor noise added to each measured output (m/s, m/s^2, rad/s)."""


@dataclass(frozen=True)
class VehicleParameters:
    """A vehicle (SI units); the defaults are a Volvo-V70-like front-wheel-drive estate car."""

    mass: float = 1700.0  # kg
    yaw_inertia: float = 2900.0  # kg m^2
    a: float = 1.10  # CG to front axle, m (about 60 % of the weight on the front axle)
    b: float = 1.66  # CG to rear axle, m (wheelbase 2.76 m)
    track: float = 1.56  # m
    drag: float = 0.43  # C_A = 0.5 rho c_w A, kg/m
    rolling: float = 0.012  # rolling resistance coefficient
    # magic formula F = mu Fz D sin(C atan(B x)); longitudinal (x = slip ratio), lateral (x = slip angle, rad)
    bx: float = 12.0
    cx: float = 1.65
    by: float = 10.0
    cy: float = 1.30
    drive: str = "fwd"  # driven axle: "fwd" or "rwd"
    brake_front: float = 1.0  # share of the braking force on the front axle (1: the driven front axle alone)
    slip_noise: float = 0.0015  # std of the independent left/right slip fluctuation (road, differential)
    slip_limit: float = 0.08  # largest commanded slip (a traction control's limit)
    rear_grip: float = 1.0  # rear tyres' lateral peak (D) relative to the front's (wider rear tyres)
    esc_slip_angle: float = 0.15  # rad: side-slip angle above which stability control cuts a rear-wheel drive

    @property
    def wheelbase(self) -> float:
        return self.a + self.b


VEHICLES = {
    "v70": VehicleParameters(),
    "rwd": VehicleParameters(mass=1450.0, yaw_inertia=2050.0, a=1.25, b=1.35, track=1.52, drag=0.36, rolling=0.010,
                             bx=14.0, cx=1.55, by=12.5, cy=1.20, drive="rwd", brake_front=0.65, slip_noise=0.0008,
                             slip_limit=0.03, rear_grip=1.15),
}
"""The simulated cars: ``v70`` (the default, front-wheel drive, 1700 kg, wheelbase 2.76 m) and ``rwd`` (a
rear-wheel-drive sports saloon: 1450 kg, wheelbase 2.60 m, stiffer tyres with a lower peak, 15 % more lateral grip
at the rear (wider rear tyres: it understeers at the limit, as a road car is set up), traction control limiting the
drive slip to 3 %, brakes 65/35, a limited-slip differential's smaller left/right slip difference)."""


def _seed(seed) -> int:
    """A drive's or a variant's seed: a whole number >= 0 (numpy's generators take no other), else a
    ConfigurationError that says so."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigurationError(f"seed must be a whole number >= 0, got {seed!r}")
    return int(seed)


def vehicle_variant(base: VehicleParameters | str = "v70", seed: int = 0, spread: float = 0.1) -> VehicleParameters:
    """Another car of ``base``'s platform: mass, yaw inertia, weight distribution and tyre stiffness and shape each
    drawn uniformly within ``spread`` (share) of the base's, reproducibly from ``seed`` (a fleet of one model
    whose cars differ in load, tyres and build).

    >>> car = vehicle_variant("v70", seed=1)
    >>> car.mass != VEHICLES["v70"].mass and car.wheelbase == VEHICLES["v70"].wheelbase
    True
    """
    if isinstance(base, str):
        if base not in VEHICLES:
            raise ConfigurationError(f"unknown vehicle {base!r}; choose one of {sorted(VEHICLES)}")
        base = VEHICLES[base]
    if not 0.0 <= spread < 0.5:
        raise ConfigurationError(f"spread must be in [0, 0.5), got {spread}")
    rng = np.random.default_rng([_seed(seed), 104729])
    f = (1.0 + spread * rng.uniform(-1.0, 1.0, 6)).tolist()
    wheelbase = base.wheelbase
    a = min(max(base.a * f[2], 0.3 * wheelbase), 0.7 * wheelbase)
    return dataclasses.replace(base, mass=base.mass * f[0], yaw_inertia=base.yaw_inertia * f[1], a=a,
                               b=wheelbase - a, bx=base.bx * f[3], by=base.by * f[4], cy=base.cy * f[5])


@dataclass(frozen=True)
class Scenario:
    """Driver and road settings of a scenario."""

    speed_range: tuple[float, float]
    steer_std: float  # rad, road-wheel angle, of the band-limited part
    steer_events: float  # rad, amplitude of curves / lane changes
    event_rate: float  # events per second
    mu_start: float = 1.0
    mu_end: float = 1.0
    drop_at: float = 1.0  # fraction of the run at which mu ramps from mu_start to mu_end
    driver_grip: float | None = None  # the driver slows for curves to use at most this share of the road's grip
    description: str = ""


SCENARIOS: dict[str, Scenario] = {
    "default": Scenario(
        speed_range=(12.0, 28.0), steer_std=0.004, steer_events=0.02, event_rate=0.05,
        description="moderate driving, mostly straight ahead with curves and lane changes (like the paper's)"),
    "limit": Scenario(
        speed_range=(12.0, 22.0), steer_std=0.01, steer_events=0.09, event_rate=0.12,
        description="strong lateral excitation up to tyre saturation"),
    "drift": Scenario(
        speed_range=(12.0, 28.0), steer_std=0.004, steer_events=0.025, event_rate=0.06,
        mu_start=1.0, mu_end=0.45, drop_at=0.5, driver_grip=0.8,
        description="moderate driving; the friction coefficient drops from 1.0 to 0.45 half-way (wet road); the "
                    "driver slows for curves to keep within 80 % of the grip, so the car does not spin"),
    "highway": Scenario(
        speed_range=(24.0, 36.0), steer_std=0.0015, steer_events=0.012, event_rate=0.04,
        description="motorway: high speed, gentle lane changes and long curves"),
    "city": Scenario(
        speed_range=(4.0, 14.0), steer_std=0.012, steer_events=0.15, event_rate=0.10,
        description="town: low speed, large steering angles at junctions and roundabouts, frequent speed changes"),
}


def _smooth_noise(rng: np.random.Generator, n: int, dt: float, tau: float, std: float) -> np.ndarray:
    """Second-order low-pass filtered white noise with time constant ``tau`` and stationary std ``std``."""
    a = np.exp(-dt / tau)
    w = rng.standard_normal(n).tolist()
    x2 = np.empty(n)
    s1 = s2 = 0.0
    for k in range(n):
        s1 = a * s1 + (1 - a) * w[k]
        s2 = a * s2 + (1 - a) * s1
        x2[k] = s2
    # scaled by the realisation's own std after the filter has settled: each drive gets exactly the asked amplitude
    burn = min(n, int(5 * tau / dt))
    sd = x2[burn:].std() if n - burn > 10 else x2.std()
    return x2 / (sd if sd > 0 else 1.0) * std


def _events(rng: np.random.Generator, n: int, dt: float, rate: float, amp: float) -> np.ndarray:
    """Curves (held) and lane changes (one sine period) at random times: the driver's deliberate steering."""
    out = np.zeros(n)
    t = 0.0
    total = n * dt
    while True:
        t += rng.exponential(1.0 / rate)
        if t >= total:
            break
        k0 = int(t / dt)
        kind = rng.random()
        sign = rng.choice([-1.0, 1.0])
        a = amp * rng.uniform(0.4, 1.0) * sign
        if kind < 0.5:  # lane change: one period of a sine, 3-5 s
            dur = rng.uniform(3.0, 5.0)
            k = np.arange(k0, min(n, k0 + int(dur / dt)))
            out[k] += a * np.sin(2 * np.pi * (k - k0) * dt / dur)
        else:  # curve: raised-cosine entry, hold, exit, 6-14 s in all
            dur = rng.uniform(6.0, 14.0)
            k = np.arange(k0, min(n, k0 + int(dur / dt)))
            ph = (k - k0) * dt / dur
            out[k] += a * np.sin(np.pi * ph) ** 2
    return out


def _derivatives(p: VehicleParameters, mu: float, fz, pos_x, pos_y, state, slip, delta):
    """State derivative (dvx, dvy, dr) and the lateral acceleration a body-fixed accelerometer measures.

    Scalar Python arithmetic over the four wheels (FL, FR, RL, RR): for four elements it is several times faster
    than numpy, and the simulator calls it four times per 10 ms step.
    """
    vx, vy, r = state
    cd, sd = math.cos(delta), math.sin(delta)
    fx_tot = fy_tot = mz = 0.0
    for w in range(4):
        # wheel velocity in body axes, then slip angle (positive alpha gives a force to the left)
        wvx = vx - r * pos_y[w]
        wvy = vy + r * pos_x[w]
        steer = delta if w < 2 else 0.0
        alpha = steer - math.atan2(wvy, max(wvx, 0.5))
        fmax = mu * fz[w]
        # magic formula, pure slip; then the friction ellipse: lateral force shrinks as Fx uses the budget
        fx = fmax * math.sin(p.cx * math.atan(p.bx * slip[w]))
        fy0 = fmax * (1.0 if w < 2 else p.rear_grip) * math.sin(p.cy * math.atan(p.by * alpha))
        use = min(max(fx / fmax, -0.99), 0.99)
        fy = fy0 * math.sqrt(1.0 - use * use)
        if w < 2:  # front wheels: rotate by the road-wheel angle into body axes
            fxb, fyb = fx * cd - fy * sd, fx * sd + fy * cd
        else:
            fxb, fyb = fx, fy
        fx_tot += fxb
        fy_tot += fyb
        mz += pos_x[w] * fyb - pos_y[w] * fxb
    fx_tot -= p.drag * vx * abs(vx) + p.rolling * p.mass * G * math.tanh(vx)
    ay = fy_tot / p.mass  # dvy/dt + r vx
    return (fx_tot / p.mass + r * vy, ay - r * vx, mz / p.yaw_inertia), ay


def _driver(rng, sc, p, n_fine: int, dt: float):
    """The driver and the road on the fine grid: target speed, steering, left/right slip fluctuations (all smooth),
    friction (a ramp from ``mu_start`` to ``mu_end`` at ``drop_at``) as lists, and the ramp's first step."""
    lo, hi = sc.speed_range
    v_target = 0.5 * (lo + hi) + 0.5 * (hi - lo) * np.tanh(_smooth_noise(rng, n_fine, dt, 6.0, 1.0))
    delta = _smooth_noise(rng, n_fine, dt, 0.6, sc.steer_std) + _events(rng, n_fine, dt, sc.event_rate,
                                                                           sc.steer_events)
    slip_diff = _smooth_noise(rng, n_fine, dt, 0.4, p.slip_noise)
    slip_common = _smooth_noise(rng, n_fine, dt, 0.8, 0.002)
    drop_k = int(sc.drop_at * n_fine)
    ramp = np.clip((np.arange(n_fine) - drop_k) / (2.0 / dt), 0.0, 1.0)
    mu_fine = sc.mu_start + (sc.mu_end - sc.mu_start) * ramp
    return (*(a.tolist() for a in (v_target, delta, slip_diff, slip_common, mu_fine)), drop_k)


def _wheel_slips(p, rear: bool, fz, slip_cmd: float, common: float, diff: float) -> tuple:
    """Longitudinal slips (FL, FR, RL, RR) from the speed controller's lagged command and the left/right
    fluctuation ``common +- diff``."""
    d_l, d_r = common + diff, common - diff
    if not rear:  # the paper's car: traction and braking on the front wheels, rear wheels free
        return (slip_cmd + d_l, slip_cmd + d_r, 0.0, 0.0)
    if slip_cmd >= 0.0 or p.brake_front <= 0.0:  # rear-wheel drive, traction
        return (0.0, 0.0, slip_cmd + d_l, slip_cmd + d_r)
    # braking on both axles: the lagged command is a force on the rear axle's scale, split by the balance
    force = slip_cmd * fz[2]
    s_f = p.brake_front * force / fz[0]
    s_r = (1.0 - p.brake_front) * force / fz[2]
    return (s_f + d_l, s_f + d_r, s_r + d_l, s_r + d_r)


def _rk4_step(args: tuple, state: tuple, slip: tuple, d: float, dt: float) -> tuple:
    """One classical Runge-Kutta step of the two-track model with the inputs held over it."""
    k1, _ = _derivatives(*args, state, slip, d)
    k2, _ = _derivatives(*args, tuple(s + 0.5 * dt * g for s, g in zip(state, k1)), slip, d)
    k3, _ = _derivatives(*args, tuple(s + 0.5 * dt * g for s, g in zip(state, k2)), slip, d)
    k4, _ = _derivatives(*args, tuple(s + dt * g for s, g in zip(state, k3)), slip, d)
    return tuple(s + dt / 6.0 * (a + 2 * b + 2 * c + e) for s, a, b, c, e in zip(state, k1, k2, k3, k4))


def sensor_noise(n_samples: int, seed: int) -> dict[str, np.ndarray]:
    """The sensor noise :func:`simulate` adds to each measured output of the drive of ``seed``: output -> (n,).

    Drawn from its own generator, apart from the driver's and the road's, so a drive's noise-free outputs (its ground
    truth) are exactly its measured ones minus these, and ``simulate(..., noise=False)`` is the same trajectory.

    >>> df, clean = simulate(30, seed=4), simulate(30, seed=4, noise=False)
    >>> bool(np.allclose(df["ay"] - sensor_noise(30, 4)["ay"], clean["ay"], rtol=0, atol=1e-12))
    True
    """
    nrng = np.random.default_rng([_seed(seed), 7919])
    return {col: nrng.normal(0.0, sd, int(n_samples)) for col, sd in NOISE_STD.items()}


def simulate(n_samples: int = 2500, seed: int = 0, scenario: str = "default",
             params: VehicleParameters | str | None = None, noise: bool = True, progress=None) -> pd.DataFrame:
    """Simulate a drive sampled at 10 Hz.

    Parameters
    ----------
    n_samples : int
        Number of 10 Hz samples.
    seed : int
        Seed of every random choice (driver, noise): the same seed gives the same data.
    scenario : {"default", "limit", "drift", "highway", "city"}
        See :data:`SCENARIOS`.
    params : VehicleParameters or str, optional
        The vehicle, or the name of one of :data:`VEHICLES`; Volvo-V70-like by default.
    noise : bool
        Add sensor noise (:data:`NOISE_STD`) to the measured outputs.
    progress : callable(k), optional
        Called with the number of samples done, every 1000 samples (a long drive takes a while: about 8 ms each).

    Returns
    -------
    pandas.DataFrame
        Columns ``t, slip_fl, slip_fr, steer, vx, ay, yaw_rate`` (the schema), ``slip_rl, slip_rr`` and ``mu``
        (ground truth friction). ``df.attrs`` holds ``noise_std``, ``scenario``, ``seed``, ``vehicle`` (its drive)
        and, for ``drift``, ``drop_index`` (first sample of the friction ramp).

    Examples
    --------
    >>> df = simulate(50, seed=1)
    >>> list(df.columns)[:7]
    ['t', 'slip_fl', 'slip_fr', 'steer', 'vx', 'ay', 'yaw_rate']
    """
    if scenario not in SCENARIOS:
        raise ConfigurationError(f"unknown scenario {scenario!r}; choose one of {sorted(SCENARIOS)}")
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise ConfigurationError(f"n_samples must be a whole number of at least 1, got {n_samples!r}")
    n_samples, seed = int(n_samples), _seed(seed)
    sc = SCENARIOS[scenario]
    if isinstance(params, str):
        if params not in VEHICLES:
            raise ConfigurationError(f"unknown vehicle {params!r}; choose one of {sorted(VEHICLES)}")
        params = VEHICLES[params]
    p = params or VehicleParameters()
    if p.drive not in ("fwd", "rwd"):
        raise ConfigurationError(f"drive must be 'fwd' or 'rwd', got {p.drive!r}")
    rng = np.random.default_rng(seed)
    dt = TS / SUBSTEPS
    n_fine = n_samples * SUBSTEPS

    v_target, delta, slip_diff, slip_common, mu_fine, drop_k = _driver(rng, sc, p, n_fine, dt)
    t_fine = np.arange(n_fine) * dt

    # geometry and static wheel loads (FL, FR, RL, RR)
    pos_x = (p.a, p.a, -p.b, -p.b)
    pos_y = (p.track / 2, -p.track / 2, p.track / 2, -p.track / 2)
    fz = tuple(p.mass * G * np.array([p.b, p.b, p.a, p.a]) / (2 * p.wheelbase))

    state = (v_target[0], 0.0, 0.0)
    slip_cmd = 0.0
    rear = p.drive == "rwd"
    fz_drive = fz[2] if rear else fz[0]
    out = np.empty((n_samples, 9))
    mu_out = np.empty(n_samples)
    ay = 0.0
    for k in range(n_fine):
        vx = state[0]
        # speed controller: feed-forward for drag and rolling, proportional feedback, actuator lag 0.3 s
        v_want = v_target[k]
        if sc.driver_grip is not None and delta[k] != 0.0:  # slower in curves: v^2 |delta| / L <= grip mu g
            v_want = min(v_want, math.sqrt(sc.driver_grip * mu_fine[k] * G * p.wheelbase / abs(delta[k])))
        f_need = p.drag * vx * vx + p.rolling * p.mass * G + 0.35 * p.mass * (v_want - vx)
        s_des = f_need / (2 * fz_drive * p.bx * p.cx * mu_fine[k])
        s_des = min(max(s_des, -0.08), p.slip_limit)
        slip_cmd += dt / 0.3 * (s_des - slip_cmd)
        if rear and slip_cmd > 0.0 and abs(state[1]) > p.esc_slip_angle * abs(vx):
            slip_cmd = 0.0  # stability control: no rear drive torque while the car slides (traction at the rear
            # eats the rear tyres' lateral grip: oversteer); at the front it would be lift-off oversteer instead
        slip = _wheel_slips(p, rear, fz, slip_cmd, slip_common[k] * 0.25, slip_diff[k])
        if k % SUBSTEPS == 0:
            i = k // SUBSTEPS
            if progress is not None and i % 1000 == 0:
                progress(i)
            # the sample of tick i: inputs as applied now, outputs measured now
            _, ay = _derivatives(p, mu_fine[k], fz, pos_x, pos_y, state, slip, delta[k])
            out[i] = (t_fine[k], slip[0], slip[1], delta[k], state[0], ay, state[2], slip[2], slip[3])
            mu_out[i] = mu_fine[k]
        state = _rk4_step((p, mu_fine[k], fz, pos_x, pos_y), state, slip, delta[k], dt)

    df = pd.DataFrame(out, columns=["t", "slip_fl", "slip_fr", "steer", "vx", "ay", "yaw_rate", "slip_rl", "slip_rr"])
    df["t"] = np.round(np.arange(n_samples) * TS, 10)
    if noise:
        for col, e in sensor_noise(n_samples, seed).items():
            df[col] = df[col] + e
    df["mu"] = mu_out
    df.attrs["noise_std"] = dict(NOISE_STD) if noise else {k: 0.0 for k in NOISE_STD}
    df.attrs["scenario"] = scenario
    df.attrs["seed"] = int(seed)
    df.attrs["vehicle"] = p.drive
    if sc.mu_end != sc.mu_start:
        df.attrs["drop_index"] = int(np.ceil(drop_k / SUBSTEPS))
    return df
