"""Compiled physics kernels shared by the simulated drives: PWM amplifier current and friction.

The electrical time constant L/R (~0.3 ms) is two orders of magnitude below the 33 ms control
cycle, and the controller only ever sees cycle means, so the armature current is treated
quasi-statically: for a given duty, supply voltage and back-EMF it is the mean current of the
periodic steady state of the PWM-driven RL circuit, in continuous or discontinuous conduction.
The mechanics are integrated with Heun's method on sub-steps of the cycle (default 1 ms).

All kernels are scalar functions compiled with numba so that one motor and a thousand motors are
both fast (see ``benchmarks/bench_plant.py``); the driver loops live in :mod:`dc_motor`.
"""

from __future__ import annotations

import math

import numba

_TINY = 1e-12


@numba.njit(cache=True, inline="always")
def amplifier_duty(u: float, dead_zone: float, max_duty: float) -> float:
    """Signed PWM duty in [-max_duty, max_duty] for a clipped amplifier input u in [-1, 1].

    Inside the dead zone |u| <= dead_zone the bridge is off (duty 0); above it the duty rises
    linearly to ``max_duty`` at |u| = 1 (a bridge needs off-time for its bootstrap supply).
    """
    mag = abs(u)
    if mag <= dead_zone:
        return 0.0
    d = (mag - dead_zone) / (1.0 - dead_zone) * max_duty
    return d if u > 0.0 else -d


@numba.njit(cache=True, inline="always")
def mean_armature_current(
    duty: float,
    emf: float,
    supply: float,
    resistance: float,
    pwm_period: float,
    tau_el: float,
    on_decay: float,
) -> float:
    """Cycle-mean armature current (A) of a sign-magnitude PWM bridge with freewheeling diodes.

    Args:
        duty: Signed duty in [-1, 1] (sign = direction the bridge drives).
        emf: Back-EMF, V (Ke times motor speed, signed).
        supply: Bridge supply voltage, V (battery after sag).
        resistance: Armature resistance, Ohm.
        pwm_period: PWM period, s; 0 means infinitely fast PWM (always continuous conduction).
        tau_el: Electrical time constant L/R, s.
        on_decay: exp(-|duty| * pwm_period / tau_el), precomputed per cycle.

    In the frame of the driven direction (e = sign(duty) * emf):
    - e < 0 (driven against its motion): continuous conduction, i = (d V - e) / R.
    - 0 <= e <= V: in each period the current rises during the on-time and decays through the
      freewheeling diode; the diodes stop it at zero, so at light load it is zero for part of
      the period (discontinuous conduction) and the motor's terminal voltage is then its own
      EMF. The mean current is then larger-speed-for-less-current than a linear motor — the
      fig. 4 nonlinearity that vanishes under load.
    - e > V: the motor is faster than the supply can drive; it regenerates through the diodes,
      i = (V - e) / R, whatever the duty.
    With the bridge off (duty 0) only that last path conducts.
    """
    if duty > 0.0:
        direction = 1.0
    elif duty < 0.0:
        direction = -1.0
    else:
        direction = 1.0 if emf >= 0.0 else -1.0
    d = abs(duty)
    e = direction * emf
    if e > supply:
        return direction * (supply - e) / resistance
    ccm = (d * supply - e) / resistance
    if e <= 0.0 or pwm_period <= 0.0:
        return direction * ccm if d > 0.0 else 0.0
    # Start a period at zero current: does it reach zero again before the period ends?
    a = (supply - e) / resistance
    b = e / resistance
    i_peak = a * (1.0 - on_decay)
    t_zero = tau_el * math.log1p(i_peak / max(b, _TINY))
    if t_zero >= (1.0 - d) * pwm_period:
        return direction * ccm
    return direction * (a * d * pwm_period - b * t_zero) / pwm_period


@numba.njit(cache=True, inline="always")
def kinetic_friction(
    speed: float, coulomb: float, static: float, stribeck_speed: float, viscous: float
) -> float:
    """Friction torque (N m) opposing a moving wheel: Coulomb + Stribeck + viscous.

    ``static`` is the breakaway torque at zero speed; the Stribeck term decays from it to the
    Coulomb level with characteristic speed ``stribeck_speed`` (rad/s).
    """
    if speed == 0.0:
        return 0.0
    level = coulomb
    if stribeck_speed > 0.0:
        ratio = speed / stribeck_speed
        if ratio * ratio < 40.0:
            level += (static - coulomb) * math.exp(-ratio * ratio)
    return math.copysign(level, speed) + viscous * speed
