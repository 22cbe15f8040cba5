"""What an agent keeps of every step, as the engine does: the first value beyond the bound, the largest |theta_hat|.

After every step the agent compares its new state with
:data:`agents.model.stepper.DIVERGED_ABS` by the engine's rule (``not abs(a) <= bound``,
which catches a NaN), in the engine's order: component by component ``x``, ``v`` and,
under Algorithm 2, ``p``, ``q``; then ``theta_hat``. The first value beyond it is kept
(its step, the quantity's index in :data:`agents.model.stepper.QUANTITIES`, its
component); until then the running max of ``|theta_hat|`` over every step (its initial
value included) is kept, frozen from that state on, that state excluded.

The engine freezes every agent's max at the *run's* first such state, which an agent
does not know while it steps (a neighbour's may come first, and the agent steps a few
steps on before it hears the run stopped). So the agent also keeps, over its last
:attr:`StepWatch.window` steps, each step at which its max rose and the max then
(:meth:`StepWatch.log_rows`): from these the launcher reads the max at the run's first
such state (``sim.net.assemble``). Plain Python floats: it runs in the step loop.
"""

from __future__ import annotations

from collections import deque

from agents.model.stepper import DIVERGED_ABS, AgentStepper

LOG_MARGIN = 4096  # steps past two samples an agent may step on after the run's first bad state


class StepWatch:
    """The per-step check of one agent's state against the bound, and its running max of ``|theta_hat|``.

    Parameters
    ----------
    stepper : AgentStepper
        The agent's state, read after each step (and now: the initial state is checked too).
    sample_every : int
        Steps between samples; the log keeps ``2 sample_every + LOG_MARGIN`` steps.

    Attributes
    ----------
    theta_max : list of float
        The running max of ``|theta_hat|`` per component (empty unless Euler-Lagrange).
    first_bad : tuple of int, or None
        ``(step, quantity, component)`` of the first value beyond the bound.
    window : int
        Steps the log covers back from the agent's last step.
    """

    def __init__(self, stepper: AgentStepper, sample_every: int) -> None:
        self._st = stepper
        self.theta_max = [abs(a) for a in stepper.theta_hat]
        self.first_bad: tuple[int, int, int] | None = None
        self.window = 2 * int(sample_every) + LOG_MARGIN
        # (step, the max after it): a row where the max rose, the oldest one the max at the window's start.
        self._log: deque[tuple[int, tuple[float, ...]]] = deque([(stepper.k, tuple(self.theta_max))])
        self._find_bad()

    def resume(self, theta_max: list[float], first_bad: tuple[int, int, int] | None) -> None:
        """Take up an earlier life's max and first bad value (a rejoining agent), from the state restored now."""
        self.theta_max = [max(a, abs(b)) for a, b in zip(theta_max, self._st.theta_hat, strict=True)]
        self.first_bad = first_bad
        self._log = deque([(self._st.k, tuple(self.theta_max))])
        if first_bad is None:
            self._find_bad()

    def _find_bad(self) -> bool:
        """Keep the first value of the state now beyond the bound, if there is one; True if so."""
        st, lim = self._st, DIVERGED_ABS
        x, v, p, q = st.x, st.v, st.p, st.q
        for j in range(len(x)):
            if not abs(x[j]) <= lim:
                bad = 0
            elif not abs(v[j]) <= lim:
                bad = 1
            elif p is not None and not abs(p[j]) <= lim:
                bad = 3
            elif q is not None and not abs(q[j]) <= lim:
                bad = 4
            else:
                continue
            self.first_bad = (st.k, bad, j)
            return True
        for j, a in enumerate(st.theta_hat):
            if not abs(a) <= lim:
                self.first_bad = (st.k, 2, j)
                return True
        return False

    def check(self) -> None:
        """After a step: the new state against the bound and, while none was beyond it, the running max."""
        if self.first_bad is not None or self._find_bad():
            return
        th, m = self._st.theta_hat, self.theta_max
        rose = False
        for j, a in enumerate(th):
            a = abs(a)
            if a > m[j]:
                m[j] = a
                rose = True
        if rose:
            log, k = self._log, self._st.k
            log.append((k, tuple(m)))
            oldest = k - self.window
            while len(log) > 1 and log[1][0] <= oldest:  # the next row is the max at the window's start
                log.popleft()

    def log_rows(self) -> list[list[float]]:
        """The log as rows ``[step, max_0, ..., max_n-1]``, steps ascending (the agent file's ``theta_hat_max_log``)."""
        return [[float(k), *m] for k, m in self._log]
