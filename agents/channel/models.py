"""The impairment models of a directed link: its delay, loss, noise, hold and staleness, as frozen values.

What a scenario's network table says and a :class:`Link` carries to its receiver;
the semantics are the package's (:mod:`agents.channel`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

CHANNELS = ("sensing", "comm")
DELAY_KINDS = ("constant", "uniform", "normal", "pareto", "empirical")
LOSS_KINDS = ("bernoulli", "gilbert-elliott")
NOISE_KINDS = ("gaussian", "ou")
STEP_TOL = 1e-9  # d / dt within this of an integer counts as that integer (0.02 / 1e-3 = 20.000000000000004)


@dataclass(frozen=True)
class Delay:
    """A delay distribution, in seconds.

    Parameters
    ----------
    kind : {"constant", "uniform", "normal", "pareto", "empirical"}
    value : float
        ``constant``.
    low, high : float
        ``uniform`` on [low, high].
    mean, std : float
        ``normal``, truncated at 0 (drawn again while negative).
    scale, shape : float
        ``pareto`` (type I): ``scale / U ** (1 / shape)``, at least ``scale``; mean
        ``shape scale / (shape - 1)`` for shape > 1.
    cap : float
        Upper bound applied to ``pareto`` (inf: none).
    samples : tuple of float
        ``empirical``: drawn uniformly from these.
    """

    kind: str = "constant"
    value: float = 0.0
    low: float = 0.0
    high: float = 0.0
    mean: float = 0.0
    std: float = 0.0
    scale: float = 0.0
    shape: float = 1.0
    cap: float = math.inf
    samples: tuple[float, ...] = ()

    @property
    def zero(self) -> bool:
        """Whether every draw is 0."""
        k = self.kind
        return (
            (k == "constant" and self.value == 0)
            or (k == "uniform" and self.high == 0)
            or (k == "normal" and self.mean == 0 and self.std == 0)
            or (k == "empirical" and not any(self.samples))
            or (k == "pareto" and (self.scale == 0 or self.cap == 0))
        )


@dataclass(frozen=True)
class Loss:
    """A loss model: ``bernoulli {p}`` or ``gilbert-elliott {p, r, loss_bad, loss_good}``.

    Gilbert-Elliott is netem's ``gemodel p r 1-h 1-k``: ``p`` and ``r`` are the
    per-message transition probabilities good -> bad and bad -> good; each
    message is lost with ``loss_bad`` or ``loss_good`` by the state it finds,
    then the state moves. The chain starts good. Long-run loss rate
    ``(p loss_bad + r loss_good) / (p + r)``.
    """

    kind: str = "bernoulli"
    p: float = 0.0
    r: float = 1.0
    loss_bad: float = 1.0
    loss_good: float = 0.0

    @property
    def zero(self) -> bool:
        """Whether no message is ever lost."""
        if self.kind == "bernoulli":
            return self.p == 0
        return self.loss_good == 0 and (self.p == 0 or self.loss_bad == 0)

    @property
    def rate(self) -> float:
        """Long-run fraction of messages lost."""
        if self.kind == "bernoulli":
            return self.p
        if self.p + self.r == 0:
            return self.loss_good
        return (self.p * self.loss_bad + self.r * self.loss_good) / (self.p + self.r)


@dataclass(frozen=True)
class ChannelModel:
    """Everything that happens to one directed link's messages (see the module docstring).

    Parameters
    ----------
    delay : Delay
    loss : Loss
    noise_std : float
        Standard deviation of the Gaussian noise added to each measured
        component (the sensing channel's); an Ornstein-Uhlenbeck process's stationary one.
    noise_tau : float
        Seconds; > 0: the noise is an Ornstein-Uhlenbeck process of this correlation
        time, sampled at the link's messages (band-limited: its power does not grow as
        the step shrinks); 0: each sample's noise is drawn afresh (white per sample).
    every : int
        A message every ``every`` steps, held between: a fresh measurement (sensing) or a
        published filter state (comm).
    duplicate : float
        Probability that a message arrives a second time.
    reorder : bool
        Whether the copy that became usable last is held, even if older.
    stale_after : float
        Seconds; held data older than this leaves the receiver's sums (inf: never).
    """

    delay: Delay = field(default_factory=Delay)
    loss: Loss = field(default_factory=Loss)
    noise_std: float = 0.0
    noise_tau: float = 0.0
    every: int = 1
    duplicate: float = 0.0
    reorder: bool = False
    stale_after: float = math.inf

    @property
    def ideal(self) -> bool:
        """Whether the link delivers every message at once, intact (today's network)."""
        return (
            self.delay.zero
            and self.loss.zero
            and self.noise_std == 0
            and self.every == 1
            and self.duplicate == 0
            and math.isinf(self.stale_after)
        )


IDEAL = ChannelModel()


@dataclass(frozen=True)
class Link:
    """One directed link ``src -> dst`` of a channel, as its receiver (``dst``) applies it.

    Parameters
    ----------
    channel : {"sensing", "comm"}
    src, dst : int
        Sender and receiver ids.
    model : ChannelModel
    seed : int
        The run's seed; with (channel, src, dst) it keys every draw of the link.
    src_period, src_offset : int
        When the sender updates, and so publishes: steps ``src_offset + n src_period``.
    """

    channel: str
    src: int
    dst: int
    model: ChannelModel = IDEAL
    seed: int = 0
    src_period: int = 1
    src_offset: int = 0

    @property
    def ideal(self) -> bool:
        """Whether every message of every step arrives at once, intact."""
        return self.model.ideal and self.src_period == 1 and self.src_offset == 0
