"""Prometheus metrics (optional: ``prometheus-client`` comes with the ``server`` extra)."""

from __future__ import annotations

from typing import Any


class Metrics:
    """The server's counters and gauges, served on 127.0.0.1:PORT when enabled.

    A registry of its own (the default) also carries prometheus-client's process, platform
    and collector figures: ``process_cpu_seconds_total``, ``process_resident_memory_bytes``,
    open file descriptors, ``python_gc_collections_total`` per generation (what a fleet's
    server spends, and whether ``fedrl.memory.tune_gc`` took)."""

    def __init__(self, port: int | None = None, registry: Any = None) -> None:
        try:
            import prometheus_client as prom
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise RuntimeError(
                "metrics need prometheus-client: pip install 'fedrl[server]'"
            ) from exc
        self.registry = registry or prom.CollectorRegistry()
        r = self.registry
        if registry is None:
            prom.ProcessCollector(registry=r)
            prom.PlatformCollector(registry=r)
            prom.GCCollector(registry=r)
        self.version = prom.Gauge(
            "fedrl_global_version", "Current global model version", registry=r
        )
        self.clients = prom.Gauge(
            "fedrl_registered_clients", "Active registered clients", registry=r
        )
        self.updates = prom.Counter("fedrl_updates_accepted_total", "Accepted updates", registry=r)
        self.rejected = prom.Counter(
            "fedrl_requests_rejected_total", "Rejected requests", ["code"], registry=r
        )
        self.bytes_in = prom.Counter("fedrl_bytes_received_total", "Update bytes", registry=r)
        self.bytes_out = prom.Counter("fedrl_bytes_sent_total", "Model bytes sent", registry=r)
        self.aggregations = prom.Histogram(
            "fedrl_aggregation_seconds", "Time to aggregate and persist a version", registry=r
        )
        self.port: int | None = None
        if port is not None:
            server, _thread = prom.start_http_server(port, addr="127.0.0.1", registry=r)
            self.port = int(server.server_port)

    def set_version(self, version: int) -> None:
        self.version.set(version)

    def set_clients(self, count: int) -> None:
        self.clients.set(count)

    def update_accepted(self, nbytes: int) -> None:
        self.updates.inc()
        self.bytes_in.inc(nbytes)

    def rejected_request(self, code: str) -> None:
        self.rejected.labels(code=code).inc()

    def model_sent(self, nbytes: int) -> None:
        self.bytes_out.inc(nbytes)

    def version_published(self, version: int, seconds: float) -> None:
        self.set_version(version)
        self.aggregations.observe(seconds)
