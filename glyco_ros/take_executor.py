"""The executor every glyco_guard node spins on: one rcl wait set, every ready entity served per wake.

Why not rclpy's SingleThreadedExecutor: for each callback it runs, its Python generator rebuilds
the wait set from every entity of the node (handles entered through an ExitStack, a new WaitSet),
wraps the callback in a Task and runs one callback per `spin_once` — most of a lockstep sample's
CPU in every node (issue #27). Here the wait set is built once and rebuilt only when the executor's
guard condition says entities changed (rclpy triggers it on every create, destroy, add_node and
create_task); after a wait every ready entity is served in the same pass, in rclpy's order (timers,
subscriptions, guard conditions, clients, services, then waitables), without a Task unless a
callback is a coroutine. The EventsExecutor was the other candidate: in this wheel its service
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
    """The entities one wait set serves, gathered from the executor's nodes."""

    def __init__(self, executor: "TakeExecutor") -> None:
        ok = lambda e: e.callback_group.can_execute(e)  # noqa: E731 - ExcludedGroup filters here
        self.subs, self.timers, self.clients, self.services, self.guards, self.waitables = \
            [], [], [], [], [], []
        for node in executor.get_nodes():
            self.subs += filter(ok, node.subscriptions)
            self.timers += filter(ok, node.timers)
            self.clients += filter(ok, node.clients)
            self.services += filter(ok, node.services)
            self.guards += filter(ok, node.guards)
            self.waitables += filter(ok, node.waitables)
        self.own_guards = [executor._guard, executor._sigint_gc]
        count = NumberOfEntities(len(self.subs), len(self.guards) + 2, len(self.timers),
                                 len(self.clients), len(self.services))
        for w in self.waitables:
            count += w.get_num_entities()
        self.wait_set = WaitSet(count.num_subscriptions, count.num_guard_conditions,
                                count.num_timers, count.num_clients, count.num_services,
                                count.num_events, executor.context.handle)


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
        with self._tasks_lock:
            tasks = list(self._tasks)
        if not tasks:
            return False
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
        for sub in plan.subs:
            ws.add_subscription(sub.handle)
        for gc in plan.guards:
            ws.add_guard_condition(gc.handle)
        for gc in plan.own_guards:
            ws.add_guard_condition(gc.handle)
        for tmr in plan.timers:
            ws.add_timer(tmr.handle)
        for cli in plan.clients:
            ws.add_client(cli.handle)
        for srv in plan.services:
            ws.add_service(srv.handle)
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
        self._serve(plan, ws, ready_waitables)

    def _serve(self, plan: _Plan, ws, ready_waitables) -> None:
        ready = set(ws.get_ready_entities("timer"))
        for tmr in plan.timers:
            if rcl_pointer(tmr) in ready and fire_timer(tmr):
                self._call(tmr.callback)
        ready = set(ws.get_ready_entities("subscription"))
        for sub in plan.subs:
            if rcl_pointer(sub) in ready:
                taken = take_message(sub)
                if taken is not None:
                    if sub._callback_type is Subscription.CallbackType.MessageOnly:
                        self._call(sub.callback, taken[0])
                    else:
                        self._call(sub.callback, *taken)
        ready = set(ws.get_ready_entities("guard_condition"))
        for gc in plan.guards:
            if rcl_pointer(gc) in ready:
                clear_guard(gc)
                self._call(gc.callback)
        ready = set(ws.get_ready_entities("client"))
        for cli in plan.clients:
            if rcl_pointer(cli) in ready:
                header, response = take_response(cli)
                if header is not None:
                    try:
                        future = cli.get_pending_request(header.request_id.sequence_number)
                    except KeyError:     # the request was cancelled
                        continue
                    future.set_result(response)
        ready = set(ws.get_ready_entities("service"))
        for srv in plan.services:
            if rcl_pointer(srv) in ready:
                request, header = take_request(srv)
                if header is not None:
                    pending = self._on_request(srv, request, header)
                    if pending is not None:
                        self.create_task(pending)
        for w in ready_waitables:
            self._drive(w.execute(w.take_data()))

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
