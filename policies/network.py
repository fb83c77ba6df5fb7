"""Message passing between agents (Algorithm 1, lines 2-3).

Every agent sends one :class:`Message` per step; the network decides which agents
receive it and when. :class:`IdealNetwork` delivers every message at once to every agent
within range (the paper's assumption). Subclasses model what real swarms see, by
overriding :meth:`Network.dropped` (loss) and :meth:`Network.delays` (latency):

* :class:`BernoulliLossNetwork` -- each link loses each packet with probability p;
* :class:`BurstyLossNetwork` -- a two-state (Gilbert-Elliott) Markov chain per link;
* :class:`DelayedNetwork` -- a fixed delay of k steps, or a random one in [k_min, k_max].

A network is reset with the scenario's r_c unless it was given its own ``comm_range``.
All randomness comes from the generator handed to :meth:`Network.reset`.

The network works on arrays: :meth:`Network.deliver` takes the senders' ids and positions of one step and
returns which (receiver, sender, sent step) messages arrive, with the links in range from a kd-tree
(no N x N matrix) and the packets in flight as arrays; what a message carries stays with the sender
(NLDMPF keeps its plans by step). :meth:`Network.exchange` is the same with :class:`Message` objects.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from flockenv.neighbours import neighbour_pairs
from flockenv.validation import integer, optional_real, real

MAX_DELAY = 10**9
"""The longest delay [steps] a network takes (longer than any episode; step counts are 64-bit integers)."""


@dataclass(frozen=True)
class Message:
    """What agent ``sender`` broadcasts at ``step``: its state x_{j,k} and last plan U*_{j,k-1}."""

    sender: int
    step: int
    state: np.ndarray
    payload: Any = None


class Network:
    """Delivers the messages of one step; loss and delay are left to subclasses."""

    def __init__(self, comm_range: float | None = None) -> None:
        comm_range = optional_real("comm_range", comm_range, positive=True)
        self.comm_range = comm_range
        """Range [m] within which a message arrives; None = the scenario's r_c."""
        self._range = comm_range if comm_range is not None else np.inf
        self.rng = np.random.default_rng(0)
        self._clear_flight()
        self.sent = self.lost = 0

    def _clear_flight(self) -> None:
        # packets in flight: arrival step, receiver row, sender id, sent step (arrays of one length)
        self._arrival, self._receiver, self._sender, self._sent = (np.zeros(0, dtype=np.int64) for _ in range(4))
        self._messages: dict[tuple[int, int], Message] = {}  # what exchange()'s packets carry, by (sender, step)

    def reset(self, comm_range: float, rng: np.random.Generator | None = None) -> None:
        """Start a new episode with the scenario's r_c (unless a range was given)."""
        self._range = self.comm_range if self.comm_range is not None else comm_range
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self._clear_flight()
        self.sent = self.lost = 0

    def in_range(self, positions: np.ndarray) -> np.ndarray:
        """Boolean (N, N): receiver i hears sender j (centre distance < range, j != i)."""
        receivers, senders = self.links(positions)
        hears = np.zeros((len(positions), len(positions)), dtype=bool)
        hears[receivers, senders] = True
        return hears

    def links(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The (receiver, sender) rows in range (centre distance < range), sorted by receiver then sender."""
        positions = np.asarray(positions, dtype=float)
        if np.isfinite(self._range):
            return neighbour_pairs(positions, self._range)
        n = len(positions)  # an unlimited range: everyone hears everyone
        receivers, senders = np.divmod(np.arange(n * n), n)
        keep = receivers != senders
        return receivers[keep], senders[keep]

    def dropped(self, receivers: np.ndarray, senders: np.ndarray) -> np.ndarray:
        """Which of these links lose this step's packet (bool per link). Ideal: none."""
        return np.zeros(len(receivers), dtype=bool)

    def delays(self, receivers: np.ndarray, senders: np.ndarray) -> np.ndarray:
        """Delay in steps of each delivered packet. Ideal: 0."""
        return np.zeros(len(receivers), dtype=np.int64)

    def deliver(self, sender_ids: np.ndarray, positions: np.ndarray, step: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Send one message from every row (agent ``sender_ids[r]`` at ``positions[r]``) at ``step``; return the
        messages that arrive by ``step``: receiver rows, sender ids and sent steps, the newest per (receiver,
        sender), sorted by receiver row then sender id."""
        sender_ids = np.asarray(sender_ids, dtype=np.int64)
        receivers, senders = self.links(positions)
        lost = self.dropped(receivers, senders)
        self.sent += len(receivers)
        self.lost += int(lost.sum())
        keep = ~lost
        receivers, senders = receivers[keep], senders[keep]
        arrival = step + self.delays(receivers, senders)
        arrival = np.concatenate([self._arrival, np.asarray(arrival, dtype=np.int64)])
        receiver = np.concatenate([self._receiver, receivers])
        sender = np.concatenate([self._sender, sender_ids[senders]])
        sent = np.concatenate([self._sent, np.full(len(receivers), step, dtype=np.int64)])
        now = arrival <= step
        later = ~now
        self._arrival, self._receiver, self._sender, self._sent = arrival[later], receiver[later], sender[later], \
            sent[later]
        receiver, sender, sent = receiver[now], sender[now], sent[now]
        order = np.lexsort((-sent, sender, receiver))  # per (receiver, sender) the newest first
        receiver, sender, sent = receiver[order], sender[order], sent[order]
        first = np.ones(len(receiver), dtype=bool)
        first[1:] = (receiver[1:] != receiver[:-1]) | (sender[1:] != sender[:-1])
        return receiver[first], sender[first], sent[first]

    def exchange(self, messages: list[Message], positions: np.ndarray, step: int | None = None
                 ) -> list[dict[int, Message]]:
        """Inbox of every agent (by row of ``messages``): sender id -> newest message arrived by now.

        ``positions`` (N, 2) are the agents' own positions, row r for ``messages[r]``; :meth:`deliver` with
        the messages kept by (sender, step) until they arrive.
        """
        n = len(messages)
        now = messages[0].step if step is None and n else (step or 0)
        ids = np.array([m.sender for m in messages], dtype=np.int64)
        self._messages.update({(m.sender, now): m for m in messages})
        receivers, senders, sent = self.deliver(ids, positions, now)
        inboxes: list[dict[int, Message]] = [{} for _ in range(n)]
        for r, s, t in zip(receivers.tolist(), senders.tolist(), sent.tolist(), strict=True):
            inboxes[r][s] = self._messages[(s, t)]
        oldest = min(self._sent.min(initial=now), now)  # forget what can no longer arrive
        self._messages = {key: m for key, m in self._messages.items() if key[1] >= oldest}
        return inboxes


class IdealNetwork(Network):
    """Ideal communication within range r_c: no loss, no delay (Algorithm 1's assumption)."""


class BernoulliLossNetwork(Network):
    """Each link loses each packet independently with probability ``p``."""

    def __init__(self, p: float, comm_range: float | None = None) -> None:
        super().__init__(comm_range)
        self.p = real("loss probability p", p, low=0.0, high=1.0)

    def dropped(self, receivers: np.ndarray, senders: np.ndarray) -> np.ndarray:
        return self.rng.random(len(receivers)) < self.p


class BurstyLossNetwork(Network):
    """Gilbert-Elliott loss: every link is a two-state Markov chain (good, bad).

    Each step a good link turns bad with probability ``p_bad`` and a bad one recovers with
    ``p_recover``; packets are lost with ``loss_good`` in the good and ``loss_bad`` in the
    bad state. The mean loss rate is ``(p_recover loss_good + p_bad loss_bad) / (p_bad + p_recover)``.
    """

    def __init__(self, p_bad: float, p_recover: float, loss_good: float = 0.0, loss_bad: float = 1.0,
                 comm_range: float | None = None) -> None:
        super().__init__(comm_range)
        for name, v in (("p_bad", p_bad), ("p_recover", p_recover), ("loss_good", loss_good),
                        ("loss_bad", loss_bad)):
            real(name, v, low=0.0, high=1.0)
        self.p_bad, self.p_recover = float(p_bad), float(p_recover)
        self.loss_good, self.loss_bad = float(loss_good), float(loss_bad)
        self._bad: dict[tuple[int, int], bool] = {}

    @property
    def mean_loss(self) -> float:
        total = self.p_bad + self.p_recover
        return self.loss_good if total == 0 else (self.p_recover * self.loss_good + self.p_bad * self.loss_bad) / total

    def reset(self, comm_range: float, rng: np.random.Generator | None = None) -> None:
        super().reset(comm_range, rng)
        self._bad = {}

    def dropped(self, receivers: np.ndarray, senders: np.ndarray) -> np.ndarray:
        u = self.rng.random((2, len(receivers)))
        lost = np.zeros(len(receivers), dtype=bool)
        for k, link in enumerate(zip(receivers.tolist(), senders.tolist(), strict=True)):
            bad = self._bad.get(link, False)
            bad = (u[0, k] >= self.p_recover) if bad else (u[0, k] < self.p_bad)
            self._bad[link] = bad
            lost[k] = u[1, k] < (self.loss_bad if bad else self.loss_good)
        return lost


class DelayedNetwork(Network):
    """Every packet arrives ``delay`` steps late, or a uniform random delay in ``[delay, max_delay]``."""

    def __init__(self, delay: int, max_delay: int | None = None, comm_range: float | None = None) -> None:
        super().__init__(comm_range)
        delay = integer("delay", delay, 0, MAX_DELAY)
        if max_delay is not None:
            max_delay = integer("max_delay", max_delay, delay, MAX_DELAY)
        self.delay, self.max_delay = delay, max_delay

    def delays(self, receivers: np.ndarray, senders: np.ndarray) -> np.ndarray:
        if self.max_delay is None:
            return np.full(len(receivers), self.delay, dtype=np.int64)
        return self.rng.integers(self.delay, self.max_delay + 1, len(receivers))


class LossyDelayedNetwork(BernoulliLossNetwork):
    """Bernoulli loss ``p`` and a fixed delay of ``delay`` steps together."""

    def __init__(self, p: float, delay: int, comm_range: float | None = None) -> None:
        super().__init__(p, comm_range)
        self.delay = integer("delay", delay, 0, MAX_DELAY)

    def delays(self, receivers: np.ndarray, senders: np.ndarray) -> np.ndarray:
        return np.full(len(receivers), self.delay, dtype=np.int64)
