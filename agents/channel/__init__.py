r"""The impairment models of the two channels: delay, loss, bursts, duplication, reordering, noise, hold.

Pure maths, no I/O. The in-process engine and the agent process call the same
functions, so a lockstep networked run applies exactly the draws the engine
applies. What this package answers, for every directed link j -> i of the
channel an algorithm reads (``sensing`` for Algorithm 1, ``comm`` for
Algorithm 2) and every step k: which of j's past messages does i hold at k,
with which noise, and is it fresh enough to use.

Semantics, at the receiving end of link j -> i:

- j offers a message at each step m at which it updates (every ``period``
  steps from ``offset``) and, on the sensing channel, ``m % every == 0`` (a
  fresh measurement every ``every`` steps, held between);
- each offered message is lost (Bernoulli, or a Gilbert-Elliott chain whose
  state moves once per offered message) or delayed by d seconds, then usable
  from step ``m + ceil(d / dt)``; with probability ``duplicate`` it arrives a
  second time, with a delay of its own;
- at each step i holds, per neighbour, the newest usable message (the largest
  m; with ``reorder`` the one that became usable last, the largest m among
  those that became usable at the same step) and keeps it until another is
  usable; a usable copy that is not taken is counted as ``discarded_old``;
- before its first usable message, and while its held message is older than
  ``stale_after`` seconds, the neighbour is left out of i's sums.

Randomness is counter-based: every draw for link (channel, j, i), purpose and
message step m is SplitMix64's output at counter m for a key hashed from
``(seed, channel, j, i, purpose)``, so any subset of the draws, taken in any
order and any chunking (all links and steps at once in the engine, one
message at a time in an agent), has the same values. SplitMix64 is the
generator that seeds xoshiro and passes BigCrush; here it is evaluated on
numpy ``uint64`` arrays.

The modules, one job each: :mod:`~agents.channel.models` (the impairment
models), :mod:`~agents.channel.streams` (the counter-based streams),
:mod:`~agents.channel.table` (links as arrays), :mod:`~agents.channel.draws`
(delays and noise from the uniforms), :mod:`~agents.channel.fates` (what happens
to each message), :mod:`~agents.channel.counts` (what is counted),
:mod:`~agents.channel.schedule` (what each receiver holds, step by step) and
:mod:`~agents.channel.loops` (the same draws and schedule as the loops the engine
compiles).
"""
