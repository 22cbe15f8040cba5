"""The small transport interface an agent talks to, over Zenoh or in memory.

An agent needs four things of the network: publish bytes on a key, subscribe to
keys and read what arrived (with a deadline), declare its liveliness token and
see which tokens are alive. The package has a module per job:

- :mod:`agents.transport.interface`: the interface (:class:`~agents.transport.interface.Transport`,
  :class:`~agents.transport.interface.Inbox`, :class:`~agents.transport.interface.Delivery`) and key matching;
- :mod:`agents.transport.memory`: the in-process bus the tests run agents on (threads of one process);
- :mod:`agents.transport.session`: the Zenoh configuration of every process (agents, router,
  recorder, launcher) and its credentials;
- :mod:`agents.transport.zenoh_transport`: the interface on an open ``zenoh.Session``;
- :mod:`agents.transport.closing`: the guard that ends a process whose session close hangs.

The transport carries every publication as it was published, over Zenoh or in
memory alike: it impairs nothing. The impairments (loss, delay, duplicates,
reordering, staleness, sensing noise) are a function of (seed, link, step) in
:mod:`agents.channel`, and the receiving agent applies them to what arrives:
its receiver (:mod:`agents.node.receiver`) draws the fates of its own incoming
links and holds, at each step, the message that fate schedule names (in
realtime, a message is held back until its send time plus its drawn delay),
exactly as the in-process engine does for every link at once.
"""
