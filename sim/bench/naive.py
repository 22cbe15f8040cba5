"""The naive reference loop ``hetdat bench engine`` compares the engine with.

A deliberately plain numpy implementation of Algorithm 1 with the boundary
layer, written the way the independent reference of ``tests/data`` was: one
Python loop over steps and, inside it, over agents, each agent's reference,
relative position, law and plant as small numpy vectors. It shares no code
with the engine or the laws of :mod:`agents.model.laws` (it reads the scenario's
specs only), so the benchmark's ratio is between two implementations of the
same run, and its samples are compared with the engine's.

Only what the benchmark's run needs: single and double integrators and point
masses, Algorithm 1, ``sat`` with the scenario's width, ideal links.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from sim.scenario.model import Scenario


def naive_alg1(scn: Scenario) -> NDArray:
    """Run ``scn`` (Algorithm 1, ``sat``) the naive way; positions at every sample, shape (S, N, p).

    Raises
    ------
    ValueError
        For a scenario outside what the loop implements (see the module docstring).
    """
    if scn.algorithm != 1 or scn.options.sign != "sat":
        raise ValueError("the naive reference runs Algorithm 1 with sign = sat only")
    agents = scn.agents
    if any(a.kind == "euler-lagrange" and type(a.plant).__name__ != "PointMass" for a in agents):
        raise ValueError("the naive reference knows the point mass only")
    dt, n_steps, every, eps = scn.run.dt, scn.run.n_steps, scn.run.sample_every, scn.options.eps
    index = {a.id: n for n, a in enumerate(agents)}
    x = [np.array(a.x0, dtype=float) for a in agents]
    v = [np.array(a.v0, dtype=float) for a in agents]
    th = [np.array(a.theta_hat0, dtype=float) for a in agents]
    samples = []
    for k in range(n_steps + 1):
        if k % every == 0 or k == n_steps:
            samples.append(np.array(x))
        if k == n_steps:
            break
        t = k * dt
        new_x, new_v, new_th = list(x), list(v), list(th)
        for i, a in enumerate(agents):
            ref = a.reference
            r = np.array(ref.offset) + np.array(ref.slope) * t
            vr = np.array(ref.slope, dtype=float)
            ar = np.zeros(len(r))
            for amp, w, ph in zip(ref.amplitude, ref.omega, ref.phase, strict=True):
                amp, w, ph = np.array(amp), np.array(w), np.array(ph)
                r = r + amp * np.sin(w * t + ph)
                vr = vr + amp * w * np.cos(w * t + ph)
                ar = ar - amp * w * w * np.sin(w * t + ph)
            e = np.zeros(len(r))
            for j in a.neighbours:
                e = e + (x[i] - x[index[j]])
            sat = np.clip(e / eps, -1.0, 1.0)
            beta, alpha = a.gains.beta, a.gains.alpha
            if a.kind == "single":
                u = -beta * sat - (x[i] - r) + vr
                new_x[i] = x[i] + dt * u
                new_v[i] = u
            elif a.kind == "double":
                u = -beta * sat - e - (x[i] - r) - 2.0 * (v[i] - vr) + ar
                new_x[i] = x[i] + dt * v[i]
                new_v[i] = v[i] + dt * u
            else:
                nu = -beta * sat - (x[i] - r) + vr
                ups = -(v[i] - vr) + ar
                s = v[i] - nu
                Y = np.stack([ups, nu], axis=1)
                u = Y @ th[i] - alpha * s - e
                new_th[i] = th[i] - dt * (Y.T @ s)
                m, c = float(a.plant.m), float(a.plant.c)  # type: ignore[union-attr, arg-type]
                new_x[i] = x[i] + dt * v[i]
                new_v[i] = v[i] + dt * (u - c * v[i]) / m
        x, v, th = new_x, new_v, new_th
    return np.array(samples)


__all__ = ["naive_alg1"]
