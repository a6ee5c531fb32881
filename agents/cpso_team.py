"""CPSO's robots of one process, batched: one compiled call per generation for all of them.

A CPSOTeam (agents/team.py Team) holds its robots' swarms and plans in one set of arrays
(agents/cpso_agent.py CPSOArrays) and runs each generation of all of them in one call of
agents/cpso.py's kernel, over the machine's threads. Each robot's work before and after
its rounds (its state, sensing and warm start, its Control) is its CPSOAgent's, on its
rows of those arrays, so a robot computes the same bits here as alone.

The links between two robots of the team are held in memory when the link model is
perfect (`DirectLinks`): a round's publication and the neighbours' takes are one compiled
call, a best taken is the newest its sender published by the round, and each is counted
as the inbox counts it (received, bytes). Every other link goes through the runtime's
exchange, a message at a time (the inbox's link model).

Two schedules of a step's rounds, each giving every robot what the simulated time (or
the wall clock) says it holds:
- lockstep: every robot at one pace: each generation one call for all, every K-th
  exchanged. In a process whose robots other processes hear (in sync mode), those robots
  run an exchange round's generation first and publish, so that their bests travel while
  the others compute: about 7 % off the step of a ring of 96 in two processes.
- timed: robots at their own paces (per-robot generation times), each exchange round at
  its simulated time.
A robot takes a round's bests once every neighbour has published its own of that time, so
a sender's newest publication is the one due. (A schedule in which each robot ran on as
soon as its own inputs were in was tried for processes of several robots: its bookkeeping
cost more than the waits it saved, about 1,600 passes a tick for 48 robots, and it was
slower than lockstep.)
"""

from __future__ import annotations

import time

import numba
import numpy as np
from numba import njit, prange

from agents import cpso
from agents.cpso import plan_rollout_into, robot_generation
from agents.team import Team
from broker_free_sim.codec import best_size_base, uint_size
from broker_free_sim.messages import LINK_COUNTS, Best

NONE = -1  # no stamp, no sequence number: nothing newer handed over


@njit(cache=True)
def _publish(publishing, tick, rounds, robots, active, seq, sent, size_base, from_swarms, pbest, best, pbest_cost,
             pose, pub_pose, pub_plan, pub_cost, pub_stamp, pub_seq, pub_rollout, roll_out, best_rollout, dt, buf,
             slot_sender, slot_receiver, received, sent_bytes, received_bytes):
    """The robots in `publishing` (a mask by team index) publish their round rounds[r] of
    `tick`: the swarm's global best (from_swarms; round 0's warm start is in place
    already), numbered and, if roll_out (someone in the team hears it), with its rollout
    for all its receivers (the generation's, best_rollout; round 0's rolled out here);
    every live receiver of an in-memory link is offered it, counted as the inbox counts a
    delivered best (bytes as codec.wire_size)."""
    for r in range(publishing.shape[0]):
        if not publishing[r]:
            continue
        if from_swarms:
            b = best[r]
            for i in range(pbest.shape[1]):
                pub_plan[r, i] = pbest[r, i, b]
            pub_cost[r] = pbest_cost[r, b]
            pub_pose[r] = pose[r]
        seq[r] += 1
        sent[r] += 1
        pub_stamp[r, 0], pub_stamp[r, 1] = tick, rounds[r]
        pub_seq[r] = seq[r]
        if roll_out:
            if from_swarms:
                pub_rollout[r] = best_rollout[r]
            else:
                plan_rollout_into(pub_pose[r], pub_plan[r], dt, pub_rollout[r], buf)
    for e in range(slot_sender.shape[0]):
        s = slot_sender[e]
        if s >= 0 and publishing[s] and active[slot_receiver[e]]:
            received[e] += 1
            size = size_base + uint_size(robots[s]) + uint_size(tick) + uint_size(rounds[s]) + uint_size(seq[s])
            sent_bytes[e] += size
            received_bytes[e] += size


@njit(cache=True)
def _take(taking, tick, since, slot_sender, slot_receiver, taken, pub_pose, pub_plan, pub_stamp, pub_seq, pub_rollout,
          nb_poses, nb_plans, nb_shifts, nb_stamp, nb_rollout, nb_fresh, shift_of_age, missed, handed):
    """The takes on the in-memory links of the receivers in `taking` (a mask) at their round
    of `tick`: a slot whose sender's newest publication (every schedule takes a round once
    its neighbours published theirs of that time, and none before) is newer than what the
    slot took last, and was made while the receiver lived (since its `since` tick), hands
    it over, into the receiver's table of plans, aged to the tick; any other counts a miss.
    handed (E, 3): what each slot handed over, NONE for nothing."""
    for e in range(slot_sender.shape[0]):
        s, r = slot_sender[e], slot_receiver[e]
        if s < 0 or not taking[r]:
            continue
        st, sr = pub_stamp[s, 0], pub_stamp[s, 1]
        if st >= since[r] and (st > taken[e, 0] or (st == taken[e, 0] and sr > taken[e, 1])):
            taken[e, 0], taken[e, 1] = st, sr
            nb_stamp[e, 0], nb_stamp[e, 1] = st, sr
            nb_poses[e] = pub_pose[s]
            nb_plans[e] = pub_plan[s]
            nb_rollout[e] = pub_rollout[s]  # rolled out once, by its publication
            nb_fresh[e] = True
            age = tick - st
            nb_shifts[e] = shift_of_age[age] if age < shift_of_age.shape[0] else -1
            handed[e, 0], handed[e, 1], handed[e, 2] = st, sr, pub_seq[s]
        else:
            missed[e] += 1
            handed[e, 0], handed[e, 1], handed[e, 2] = NONE, NONE, NONE


@njit(cache=True, parallel=True)
def _direct_rounds(parallel, tick, live, mask, round_of, g, last, every, inertia, roll, publish, take, inputs):
    """The rounds after generation g of a step that no robot outside the team takes part
    in, up to the last round before the step's final one, all in one call: each exchange
    interval's generations (the one before its round rolling the new bests out), then the
    round's publication and takes on the in-memory links, as the lockstep schedule's calls
    do one by one. publish, take: _publish's and _take's arguments after the round's
    (mask, tick, rounds) and (mask, tick). Returns the generation it stopped after."""
    while True:
        nxt = min((g // every + 1) * every, last)
        if nxt == last:
            return g
        for gg in range(g + 1, nxt + 1):
            w = inertia[gg - 1]
            for t in range(live.shape[0]):
                roll[live[t]] = gg == nxt
            if parallel:  # (no array expression in this function: each would be a parallel loop of its own)
                for t in prange(live.shape[0]):
                    robot_generation(live[t], gg, w, True, *inputs)  # moving: gg < last
            else:
                for t in range(live.shape[0]):
                    robot_generation(live[t], gg, w, True, *inputs)
        for t in range(live.shape[0]):
            round_of[live[t]] = nxt
        _publish(mask, tick, round_of, *publish)
        _take(mask, tick, *take)
        g = nxt


class DirectLinks:
    """The team's in-memory links (see the module docstring). Per robot, its newest
    publication; per slot of the team's table of plans held
    whose sender is in the team (sender: its team index, -1 for a slot heard through the
    exchange), the stamp it took last, the inbox's counts and what its last take handed
    over; per receiver, the tick it started at (a restarted agent hears nothing before)."""

    def __init__(self, arrays, team_index: dict[int, int], enabled: bool):
        m, e, d = len(arrays.robots), len(arrays.senders), arrays.nb_plans.shape[1]
        self.sender = np.array([team_index.get(int(i), -1) if enabled else -1 for i in arrays.senders], np.int64)
        self.receiver = np.repeat(np.arange(m, dtype=np.int64), np.diff(arrays.nb_ptr))
        self.taken = np.full((e, 2), NONE, np.int64)
        self.since = np.zeros(m, np.int64)
        self.counts = {name: np.zeros(e, np.int64) for name in LINK_COUNTS}
        self.handed = np.full((e, 3), NONE, np.int64)
        self.pub_pose, self.pub_plan, self.pub_cost = np.zeros((m, 3)), np.zeros((m, d)), np.zeros(m)
        self.pub_stamp = np.full((m, 2), NONE, np.int64)
        self.pub_seq = np.zeros(m, np.int64)
        self.pub_rollout = np.zeros((m, arrays.nb_rollout.shape[1], 3))  # each newest publication rolled out
        self.buf = np.zeros((arrays.nb_rollout.shape[1], 3, 1))

    def restart(self, r: int, slots: slice, tick: int) -> None:
        """Robot r is a new agent from `tick` on: it heard nothing before."""
        self.taken[slots] = NONE
        self.since[r] = tick

    def take_counts(self, slots: slice) -> dict:
        """The counts of these slots since the last call, and zero them."""
        out = {name: c[slots].copy() for name, c in self.counts.items()}
        for c in self.counts.values():
            c[slots] = 0
        return out


class CPSOTeam(Team):
    """CPSO's robots of a process (see the module docstring)."""

    def __init__(self, scenario, robots, direct_links: bool):
        super().__init__(scenario, robots, direct_links)
        from agents.cpso_agent import CPSOAgent  # noqa: PLC0415 -- it imports the team's base
        self.cls = CPSOAgent
        self.arrays = CPSOAgent.Arrays(scenario, self.robots)
        self.controllers = [CPSOAgent(scenario, j, self.arrays, r) for r, j in enumerate(self.robots)]
        self.links = DirectLinks(self.arrays, self.index, direct_links)
        self.any_direct = bool((self.links.sender >= 0).any())
        of_age = self.controllers[0].shift_of_age
        self.shift_of_age = np.array([of_age(a) for a in range(scenario.ticks + 1) if of_age(a) >= 0], np.int64)
        self.size_base = best_size_base(self.arrays.nb_plans.shape[1])
        self.heard_outside = np.array([bool(self.listeners(j)) for j in self.robots], np.bool_)
        self.hears_outside = np.array([bool(self.exchanged(j)) for j in self.robots], np.bool_)
        self.last_of = np.array([c.rounds for c in self.controllers], np.int64)
        self.exchanged_slot = self.links.sender < 0  # the slots heard through the exchange
        self._restarted: set[int] = set()  # robots restarted since the last step (their links forget)
        m = len(self.robots)
        self._mask = np.zeros(m, np.bool_)  # a publication's or a take's robots
        self._round_of = np.zeros(m, np.int64)  # each robot's round of a publication or take

    def restart(self, robot: int) -> None:
        super().restart(robot)
        r = self.index[robot]
        self.controllers[r] = self.cls(self.scenario, robot, self.arrays, r)
        self._restarted.add(r)

    def link_counts(self, robot: int) -> dict:
        return self.links.take_counts(self.arrays.slots(self.index[robot]))

    # -- one control step of every active robot ---------------------------------------
    def step(self, states, exchange, stop=None):
        a, links = self.arrays, self.links
        live = np.array([r for r in np.flatnonzero(self.active) if self.robots[r] in states], np.int64)
        if not len(live):
            return {}
        ctrls = self.controllers
        tick = states[self.robots[live[0]]].tick
        for r in self._restarted:  # back at this tick: it hears from here on
            links.restart(r, a.slots(r), tick)
        self._restarted = set()
        ref = ctrls[live[0]].reference_of(tick)
        for r in live:
            c = ctrls[r]
            c.open_step(states[self.robots[r]], ref)
            links.pub_pose[r], links.pub_plan[r], links.pub_cost[r] = c._sent_pose, c._warm, np.nan  # round 0's best
        a.gather_sensed(ctrls)
        inputs = a.inputs(ctrls[live[0]], tick)
        zeros = np.zeros(len(live), np.int64)
        self._publish(tick, live, zeros, zeros.astype(np.bool_), exchange, from_swarms=False)
        self._take(tick, live, zeros, exchange)
        t0 = time.perf_counter()  # each swarm seeded from its warm start and the neighbours' just in, one call
        for r in live:
            a.warm[r] = ctrls[r]._warm
        a.seed_swarms(live, tick)
        a.compute_s[live] += (time.perf_counter() - t0) / len(live)
        last = self.last_of[live]
        lockstep = self.timing.lockstep and (last == last[0]).all()
        if lockstep:
            finals = self._lockstep_rounds(tick, live, int(last[0]), inputs, exchange, stop)
        else:
            finals = self._timed_rounds(tick, live, inputs, exchange)
        controls = {}
        for r, g in sorted(finals.items()):
            c = ctrls[r]
            t0 = time.perf_counter()
            controls[self.robots[r]] = c.close_step(a.gbest(r), a.gbest_cost(r), a.costs[r, :g].copy(),
                                                    a.spreads[r, :g].copy())
            a.compute_s[r] += time.perf_counter() - t0
        return controls

    def _generation(self, which: np.ndarray, generations: np.ndarray, inputs, publishes: bool = False) -> None:
        """One compiled call: generation generations[t] of robot which[t], moving those for
        which it is not their last; publishes: each publishes after it (then, with in-memory
        links, the call rolls its new global best out for its receivers). Each robot is
        charged its share of the call's time."""
        t0 = time.perf_counter()
        n = len(which)
        self.arrays.roll[which] = publishes and self.any_direct
        kernel = cpso.team_generation if n > 1 and numba.get_num_threads() > 1 else cpso.robot_generations
        kernel(which, generations, self.arrays.inertia[generations - 1], generations < self.last_of[which], *inputs)
        self.arrays.compute_s[which] += (time.perf_counter() - t0) / n

    def _generations(self, live: np.ndarray, first: int, last_run: int, last: int, inputs, roll_last: bool,
                     stop) -> tuple[int, bool]:
        """Generations first..last_run of every robot in `live` (one pace), a call each, the
        calls' arguments filled in place; the one before an exchange (last_run) rolls the
        new global bests out when roll_last. Returns the last generation run and whether an
        anytime stop (stop(), asked after each but the step's last) ended them there."""
        a, n = self.arrays, len(live)
        gens, w, move = np.empty(n, np.int64), np.empty(n), np.empty(n, np.bool_)
        kernel = cpso.team_generation if n > 1 and numba.get_num_threads() > 1 else cpso.robot_generations
        roll_any = self.any_direct and (roll_last or stop is not None)
        t0 = time.perf_counter()
        gg, stopped = first - 1, False
        for gg in range(first, last_run + 1):
            gens.fill(gg)
            w.fill(a.inertia[gg - 1])
            move.fill(gg < last)
            a.roll.fill(roll_any and (gg == last_run or stop is not None))
            kernel(live, gens, w, move, *inputs)
            if gg < last and stop is not None and stop():
                stopped = True
                break
        a.compute_s[live] += (time.perf_counter() - t0) / n
        return gg, stopped

    # -- the schedules ------------------------------------------------------------------
    def _lockstep_rounds(self, tick: int, live, last: int, inputs, exchange, stop) -> dict[int, int]:
        """Every live robot at one pace: each generation one call, every K-th and the last
        exchanged (or the one after which an anytime stop falls: the last for all). With no
        anytime stop, the robots that other processes hear run an exchange round's
        generation first and publish, so that their bests travel while the rest compute."""
        every = self.scenario.swarm.exchange_every
        n = len(live)
        out = self.heard_outside[live]
        early = stop is None and out.any() and not out.all()
        first, rest = live[out], live[~out]
        g = 0
        if stop is None and self.trace is None and self.any_direct and not (out.any() or self.hears_outside[live].any()):
            g = self._in_memory_rounds(tick, live, last, inputs)
        while True:
            nxt = min((g // every + 1) * every, last)
            stopped = False
            if early:  # the robots others hear first at the exchange's generation, published, then the rest
                if nxt > g + 1:
                    self._generations(live, g + 1, nxt - 1, last, inputs, False, None)
                for part in (first, rest):
                    self._generation(part, np.full(len(part), nxt, np.int64), inputs, publishes=True)
                    self._publish(tick, part, np.full(len(part), nxt, np.int64), np.full(len(part), nxt == last),
                                  exchange)
            else:
                nxt, stopped = self._generations(live, g + 1, nxt, last, inputs, True, stop)
            g = nxt
            final = g == last or stopped
            rounds = np.full(n, g, np.int64)
            if not early:
                self._publish(tick, live, rounds, np.full(n, final), exchange)
            if final:
                return {int(r): g for r in live}
            self._take(tick, live, rounds, exchange)

    def _in_memory_rounds(self, tick: int, live, last: int, inputs) -> int:
        """The step's rounds before its final one in one compiled call (_direct_rounds), when
        every link of the live robots is in memory and nothing is traced: the same
        generations, publications and takes as the lockstep loop's calls, none of its Python
        between two generations. Returns the generation it stopped after."""
        a, n = self.arrays, len(live)
        mask = self._mask
        mask[:] = False
        mask[live] = True
        t0 = time.perf_counter()
        g = _direct_rounds(n > 1 and numba.get_num_threads() > 1, tick, live, mask, self._round_of, 0, last,
                           self.scenario.swarm.exchange_every, a.inertia, a.roll, self._publish_args(True),
                           self._take_args(), tuple(inputs))
        a.compute_s[live] += (time.perf_counter() - t0) / n
        return g

    def _timed_rounds(self, tick: int, live, inputs, exchange) -> dict[int, int]:
        """Robots at their own paces (sync mode): the exchange rounds that fall at one
        simulated time exchanged together; before it, each of those robots' generations,
        each generation one call for the robots that run it."""
        timing, every = self.timing, self.scenario.swarm.exchange_every
        done = {int(r): 0 for r in live}
        finals: dict[int, int] = {}
        while done:
            nxt = {r: min((g // every + 1) * every, int(self.last_of[r])) for r, g in done.items()}
            at = {r: timing.round_time(self.robots[r], tick, n) for r, n in nxt.items()}
            now = min(at.values())
            due = np.array(sorted(r for r in done if at[r] == now), np.int64)
            for g in range(min(done[r] for r in due) + 1, max(nxt[r] for r in due) + 1):
                which = np.array([r for r in due if done[r] < g <= nxt[r]], np.int64)
                if len(which):
                    self._generation(which, np.full(len(which), g, np.int64), inputs, publishes=True)
            rounds = np.array([nxt[r] for r in due], np.int64)
            last = rounds == self.last_of[due]
            self._publish(tick, due, rounds, last, exchange)
            self._take(tick, due[~last], rounds[~last], exchange)
            for r, g, final in zip(due.tolist(), rounds.tolist(), last.tolist()):
                if final:
                    finals[r] = g
                    del done[r]
                else:
                    done[r] = g
        return finals

    # -- a round's exchange -------------------------------------------------------------
    def _publish(self, tick: int, due: np.ndarray, rounds: np.ndarray, finals: np.ndarray, exchange,
                 from_swarms: bool = True) -> None:
        """Robot due[t] publishes its best of round rounds[t] (its swarm's global best; round
        0's warm start is set already), final if finals[t]. The in-memory links' part is one
        compiled call; only a best heard through the exchange (or a warm start or final
        best, which the runtime records) is made a message. A final round's trace row goes
        now: nothing is taken at it."""
        links = self.links
        mask, round_of = self._mask, self._round_of
        mask[:] = False
        mask[due] = True
        round_of[due] = rounds
        _publish(mask, tick, round_of, *self._publish_args(from_swarms))
        records = getattr(exchange, "records", True)
        if self.heard_outside[due].any() or records and (rounds[0] == 0 or finals.any()):
            self._record(tick, due, rounds, finals, exchange, records)
        if self.trace is not None and finals.any():
            none = np.zeros(len(self.robots), np.bool_)
            self.trace.rounds(due[finals], rounds[finals], finals[finals], *self._newest(due[finals]), links.handed,
                              none)

    def _record(self, tick: int, due: np.ndarray, rounds: np.ndarray, finals: np.ndarray, exchange,
                records: bool = True) -> None:
        """The publications just made of the robots `due` as messages: to the exchange where
        someone outside the team hears a robot, to the runtime's record (if `records`) where
        it is a warm start or a final best."""
        a, links = self.arrays, self.links
        for t, r in enumerate(due.tolist()):
            g, final = int(rounds[t]), bool(finals[t])
            if not (records and (g == 0 or final) or self.heard_outside[r]):
                continue
            best = Best(self.robots[r], tick, g, links.pub_pose[r].copy(), links.pub_plan[r].copy(),
                        float(links.pub_cost[r]), final, int(a.seq[r]))
            if self.heard_outside[r]:
                exchange.publish(best)
            if records and (g == 0 or final):
                exchange.record(best)

    def _take(self, tick: int, which: np.ndarray, rounds: np.ndarray, exchange) -> None:
        """Robot which[t] takes its neighbours' bests at its round rounds[t]: from the
        in-memory links in one compiled call, from the exchange a robot at a time."""
        if not len(which):
            return
        a, links = self.arrays, self.links
        mask, round_of = self._mask, self._round_of
        mask[:] = False
        mask[which] = True
        round_of[which] = rounds
        if self.any_direct:
            _take(mask, tick, *self._take_args())
        handed = links.handed
        for r in which[self.hears_outside[which]].tolist():
            ctrl = self.controllers[r]
            got = exchange.take(self.robots[r], (tick, int(round_of[r])))
            ctrl.receive(got)
            if self.trace is not None:
                s = a.slots(r)
                handed[s][self.exchanged_slot[s]] = NONE
                for msg in got:
                    k = s.start + ctrl.nb_index[msg.robot]
                    if (msg.tick, msg.generation) > (handed[k, 0], handed[k, 1]):
                        handed[k] = msg.tick, msg.generation, msg.seq
        if self.trace is not None:
            self.trace.rounds(which, rounds, np.zeros(len(which), np.bool_), *self._newest(which), handed, mask)

    def _publish_args(self, from_swarms: bool) -> tuple:
        """_publish's arguments after a round's (mask, tick, rounds)."""
        a, links, c = self.arrays, self.links, self.links.counts
        return (a.robots, self.active, a.seq, a.sent, self.size_base, from_swarms, a.pbest, a.best, a.pbest_cost, a.pose,
                links.pub_pose, links.pub_plan, links.pub_cost, links.pub_stamp, links.pub_seq, links.pub_rollout,
                self.any_direct, a.best_rollout, self.scenario.mpc.prediction_dt, links.buf, links.sender,
                links.receiver, c["received"], c["bytes"], c["bytes_received"])

    def _take_args(self) -> tuple:
        """_take's arguments after a round's (mask, tick)."""
        a, links = self.arrays, self.links
        return (links.since, links.sender, links.receiver, links.taken, links.pub_pose, links.pub_plan, links.pub_stamp,
                links.pub_seq, links.pub_rollout, a.nb_poses, a.nb_plans, a.nb_shifts, a.nb_stamp, a.nb_rollout,
                a.nb_fresh, self.shift_of_age, links.counts["missed"], links.handed)

    def _newest(self, which: np.ndarray) -> tuple:
        """The newest publication of each robot in `which`, in its order (poses, plans, costs)."""
        links = self.links
        return links.pub_pose[which], links.pub_plan[which], links.pub_cost[which]
