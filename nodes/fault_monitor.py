"""Fault monitor: liveliness of the required nodes and staleness of key topics → faults + e-stop.

A required node whose liveliness token vanishes (crash, SIGKILL: seen in milliseconds; a frozen
process at lease expiry), one never seen within `startup_grace_s`, or a watched topic silent for
longer than its limit raises a `locus_msgs/Fault` (BLOCK, never dropped) and engages the e-stop,
which is re-published at `rate_hz` as a heartbeat the motor bridge requires. Faults clear when the
condition does; with `latch` the e-stop stays engaged until the monitor restarts.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from locus_runtime import messages as m
from locus_runtime.bus import TOPICS
from locus_runtime.config import ConfigError
from locus_runtime.node import Node


@dataclass(frozen=True)
class Params:
    rate_hz: float = 10.0
    required: list[str] | None = None  # default: every graph node with required: true (but this one)
    topics: dict[str, float] = field(default_factory=lambda: {"scan": 0.5, "certificates": 0.5, "cmd_vel": 0.5})
    startup_grace_s: float = 5.0
    latch: bool = False


class FaultMonitor(Node):
    Params = Params

    @property
    def rate_hz(self) -> float:
        return self.params.rate_hz

    def setup(self) -> None:
        unknown = sorted(set(self.params.topics) - set(TOPICS))
        if unknown:
            raise ConfigError(f"nodes.{self.name}.params.topics.{unknown[0]}: unknown topic")
        self.required = set(self.params.required if self.params.required is not None else
                            [n for n, spec in self.graph.nodes.items() if spec.required and n != self.name])
        self.alive: set[str] = set()
        self.seen: set[str] = set()
        self.last: dict[str, float] = {}
        self.active: dict[str, str] = {}  # fault code → message
        self.latched = ""
        self.start_t = None
        self.pub_fault = self.publisher("faults", block=True)
        self.pub_estop = self.publisher("estop", block=True)
        for topic in self.params.topics:
            self.bus.subscribe(topic, lambda raw, topic=topic: self.on_topic(topic))
        self.bus.watch_nodes(self.on_node)
        self.pub_estop.wait_matched(2.0)  # the first put after declare can be lost
        self.pub_estop.put(m.make("locus_msgs/msg/EStop", self.clock.now(), "", engaged=False, reason="starting"))

    def on_topic(self, topic: str) -> None:
        self.counters.add(topic, "received")
        self.last[topic] = self.clock.now()

    def on_node(self, name: str, alive: bool) -> None:
        with self.lock:
            if alive:
                self.alive.add(name)
                self.seen.add(name)
            else:
                self.alive.discard(name)
                if name in self.required and not self.stop_event.is_set():
                    self.log("node_lost", level="error", node=name)

    def conditions(self, now: float) -> dict[str, str]:
        """Active fault code → message, from liveliness and topic ages."""
        out = {}
        in_grace = now - self.start_t < self.params.startup_grace_s
        for name in sorted(self.required - self.alive):
            if name in self.seen:
                out[f"node_lost/{name}"] = f"required node {name} is gone"
            elif not in_grace:
                out[f"node_missing/{name}"] = f"required node {name} never came up"
        for topic, limit in self.params.topics.items():
            last = self.last.get(topic)
            if last is None:
                if not in_grace:
                    out[f"topic_silent/{topic}"] = f"no {topic} received"
            elif now - last > limit:
                out[f"topic_stale/{topic}"] = f"{topic} stale for {now - last:.2f} s (limit {limit} s)"
        return out

    def tick(self) -> None:
        now = self.clock.now()
        if self.start_t is None:
            self.start_t = now
        current = self.conditions(now)
        for code in sorted(set(current) - set(self.active)):
            self.publish_fault(now, code, current[code], True)
        for code in sorted(set(self.active) - set(current)):
            self.publish_fault(now, code, self.active[code], False)
        self.active = current
        if current and self.params.latch and not self.latched:
            self.latched = "; ".join(current.values())
        reason = self.latched or "; ".join(current.values())
        self.pub_estop.put(m.make("locus_msgs/msg/EStop", now, "", engaged=bool(reason), reason=reason))

    def publish_fault(self, now: float, code: str, message: str, active: bool) -> None:
        self.log("fault" if active else "fault_cleared", level="error" if active else "info", code=code, message=message)
        self.pub_fault.put(m.fault(now, self.name, code, message, active))


NODE = FaultMonitor

if __name__ == "__main__":
    NODE.main()
