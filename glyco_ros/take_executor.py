"""The executor every glyco_guard node spins on: one rcl wait set, every ready entity served per wake.

Why not rclpy's SingleThreadedExecutor: for each callback it runs, its Python generator rebuilds
the wait set from every entity of the node (handles entered through an ExitStack, a new WaitSet),
wraps the callback in a Task and runs one callback per `spin_once` — most of a lockstep sample's
CPU in every node (issue #27). Here the wait set is built once and rebuilt only when the executor's
guard condition says entities changed (rclpy triggers it on every create, destroy, add_node and
create_task); after a wait every ready entity is served in the same pass, in rclpy's order (waitables, then
timers, subscriptions, guard conditions, clients, services), without a Task unless a callback is a
coroutine. The EventsExecutor was the other candidate: in this wheel its service
callbacks run in C++, out of reach of the request header caller identity needs.

Services go through `CallerAwareMixin._on_request`, so current_caller() works as under
CallerAwareExecutor (the header is taken here, no copied `_take_service` on this path).
Single-threaded: entities are created and destroyed only by callbacks in this thread, between waits.
"""
from __future__ import annotations

import inspect
from typing import Optional

from rclpy.executors import Executor, ExternalShutdownException, ShutdownException
from rclpy.subscription import Subscription
from rclpy.utilities import timeout_sec_to_nsec
from rclpy.waitable import NumberOfEntities

from glyco_ros._rclpy_internals import (WaitSet, clear_guard, fire_timer, rcl_pointer, take_message,
                                        take_request, take_response)
from glyco_ros.caller_identity import CallerAwareMixin


class _Plan:
    """The entities one wait set serves, gathered from the executor's nodes, with their handles
    (added to the wait set at each wait) and their rcl pointers (to map what is ready back)."""

    KINDS = ("timer", "subscription", "guard_condition", "client", "service")

    def __init__(self, executor: "TakeExecutor") -> None:
        ok = lambda e: e.callback_group.can_execute(e)  # noqa: E731 - ExcludedGroup filters here
        by_kind = {kind: [] for kind in self.KINDS}
        self.waitables = []
        for node in executor.get_nodes():
            by_kind["timer"] += filter(ok, node.timers)
            by_kind["subscription"] += filter(ok, node.subscriptions)
            by_kind["guard_condition"] += filter(ok, node.guards)
            by_kind["client"] += filter(ok, node.clients)
            by_kind["service"] += filter(ok, node.services)
            self.waitables += filter(ok, node.waitables)
        own = [executor._guard, executor._sigint_gc]
        # per kind present: (kind, {rcl pointer: entity}) in rclpy's serving order
        self.ready_maps = [(kind, {rcl_pointer(e): e for e in entities})
                           for kind, entities in by_kind.items() if entities]
        ws_add = {"timer": "add_timer", "subscription": "add_subscription",
                  "guard_condition": "add_guard_condition", "client": "add_client",
                  "service": "add_service"}
        self.adds = [(ws_add[kind], [e.handle for e in entities])
                     for kind, entities in by_kind.items() if entities]
        self.adds.append(("add_guard_condition", [gc.handle for gc in own]))
        count = NumberOfEntities(len(by_kind["subscription"]), len(by_kind["guard_condition"]) + 2,
                                 len(by_kind["timer"]), len(by_kind["client"]),
                                 len(by_kind["service"]))
        for w in self.waitables:
            count += w.get_num_entities()
        self.wait_set = WaitSet(count.num_subscriptions, count.num_guard_conditions,
                                count.num_timers, count.num_clients, count.num_services,
                                count.num_events, executor.context.handle)
        self.adds = [(getattr(self.wait_set, name), handles) for name, handles in self.adds]


class TakeExecutor(CallerAwareMixin, Executor):
    """A single-threaded executor that serves every ready entity per wake (module docstring)."""

    def __init__(self, *, context=None) -> None:
        super().__init__(context=context)
        self._plan: Optional[_Plan] = None
        self.wakes = 0

    def wake(self) -> None:          # rclpy calls it on every entity created or destroyed
        self._plan = None
        super().wake()

    def add_node(self, node) -> bool:
        self._plan = None
        return super().add_node(node)

    def remove_node(self, node) -> None:
        self._plan = None
        super().remove_node(node)

    def spin(self) -> None:
        while self._context.ok() and not self._is_shutdown:
            self.spin_once()

    def spin_once(self, timeout_sec: Optional[float] = None) -> None:
        try:
            self._spin_once(timeout_sec)
        except ShutdownException:
            pass

    def _run_tasks(self) -> bool:
        """Resume the pending tasks (coroutine callbacks, done callbacks); True if any still waits."""
        if not self._tasks:
            return False
        with self._tasks_lock:
            tasks = list(self._tasks)
        for task, _, _ in tasks:
            if not task.done():
                task()
                if task.exception() is not None:
                    raise task.exception()
        with self._tasks_lock:
            self._tasks = [t for t in self._tasks if not t[0].done()]
            return bool(self._tasks)

    def _spin_once(self, timeout_sec: Optional[float]) -> None:
        if self._is_shutdown:
            raise ShutdownException()
        pending = self._run_tasks()
        plan = self._plan
        if plan is None:
            plan = self._plan = _Plan(self)
        ws = plan.wait_set
        ws.clear_entities()
        for add, handles in plan.adds:
            for handle in handles:
                add(handle)
        entered = []
        try:
            for w in plan.waitables:
                w.__enter__()
                entered.append(w)
                w.add_to_wait_set(ws)
            ws.wait(0 if pending else timeout_sec_to_nsec(timeout_sec))
            if self._is_shutdown:
                raise ShutdownException()
            if not self._context.ok():
                raise ExternalShutdownException()
            ready_waitables = [w for w in entered if w.is_ready(ws)]
        finally:
            for w in entered:
                w.__exit__(None, None, None)
        self.wakes += 1
        for w in ready_waitables:       # first, as rclpy: a message in hand before a watchdog timer
            self._drive(w.execute(w.take_data()))
        for kind, by_pointer in plan.ready_maps:
            for pointer in ws.get_ready_entities(kind):
                entity = by_pointer.get(pointer)
                if entity is not None:
                    self._SERVE[kind](self, entity)

    def _serve_timer(self, tmr) -> None:
        if fire_timer(tmr):
            self._call(tmr.callback)

    def _serve_subscription(self, sub) -> None:
        taken = take_message(sub)
        if taken is None:
            return
        if sub._callback_type is Subscription.CallbackType.MessageOnly:
            self._call(sub.callback, taken[0])
        else:
            self._call(sub.callback, *taken)

    def _serve_guard(self, gc) -> None:
        clear_guard(gc)
        self._call(gc.callback)

    def _serve_client(self, cli) -> None:
        header, response = take_response(cli)
        if header is None:
            return
        try:
            future = cli.get_pending_request(header.request_id.sequence_number)
        except KeyError:     # the request was cancelled
            return
        future.set_result(response)

    def _serve_service(self, srv) -> None:
        request, header = take_request(srv)
        if header is not None:
            pending = self._on_request(srv, request, header)
            if pending is not None:
                self.create_task(pending)

    _SERVE = {"timer": _serve_timer, "subscription": _serve_subscription,
              "guard_condition": _serve_guard, "client": _serve_client, "service": _serve_service}

    def _call(self, callback, *args) -> None:
        result = callback(*args)
        if inspect.iscoroutine(result):
            self._drive(result)

    def _drive(self, coro) -> None:
        """Run a coroutine (a waitable's `execute`, an async callback) to its first suspension
        here; one that suspends goes on as a task (rclpy's Task resumes a started coroutine)."""
        try:
            coro.send(None)
        except StopIteration:
            return
        self.create_task(coro)
