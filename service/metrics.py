"""Prometheus metrics: HTTP requests, job durations per stage, queue depth, failures.

Job metrics come from the job records (the truth about jobs, wherever the worker ran): at each
scrape, jobs that finished since this process started are observed once.
"""

from __future__ import annotations

import time

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from worker.states import JobState
from worker.storage import Storage

STAGE_BUCKETS = (0.01, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 600, 1800)


class Metrics:
    def __init__(self, storage: Storage) -> None:
        self.storage = storage
        self.registry = CollectorRegistry()
        self.started = time.time()
        self._seen: dict[str, float] = {}  # job id -> finish time, in the overlap
        self._watermark = self.started
        r = self.registry
        self.requests = Counter(
            "mslnet_http_requests", "HTTP requests", ["method", "route", "status"], registry=r
        )
        self.latency = Histogram(
            "mslnet_http_request_seconds", "HTTP request latency", ["method", "route"], registry=r
        )
        self.jobs = Gauge("mslnet_jobs", "Jobs held in storage, per state", ["state"], registry=r)
        self.queue_depth = Gauge("mslnet_queue_depth", "Jobs waiting for a worker", registry=r)
        self.finished = Counter(
            "mslnet_jobs_finished", "Jobs finished, per final state", ["state"], registry=r
        )
        self.failures = Counter(
            "mslnet_job_failures", "Failed jobs, per error code", ["code"], registry=r
        )
        self.stage_seconds = Histogram(
            "mslnet_job_stage_seconds",
            "Seconds per pipeline stage",
            ["stage"],
            buckets=STAGE_BUCKETS,
            registry=r,
        )
        self.job_seconds = Histogram(
            "mslnet_job_seconds",
            "Seconds from start to finish of a job",
            buckets=STAGE_BUCKETS,
            registry=r,
        )
        self.wait_seconds = Histogram(
            "mslnet_job_wait_seconds",
            "Seconds a job waited in the queue",
            buckets=STAGE_BUCKETS,
            registry=r,
        )

    def observe_request(self, method: str, route: str, status: int, seconds: float) -> None:
        self.requests.labels(method, route, str(status)).inc()
        self.latency.labels(method, route).observe(seconds)

    def refresh(self) -> None:
        """Update the job gauges and observe newly finished jobs (called before each scrape).

        Reads the job index, and only the records of jobs that finished since the last scrape
        (with a minute's overlap for a row written just after its record).
        """
        now = time.time()
        counts = {**dict.fromkeys(JobState, 0), **self.storage.index.counts()}
        since = max(self.started, self._watermark - 60.0)
        fresh = [i for i in self.storage.index.finished_since(since) if i not in self._seen]
        for record in self.storage.read_many(fresh):
            if not record.finished or record.state == JobState.EXPIRED:
                continue
            self._seen[record.id] = record.finished_at or now
            self.finished.labels(record.state).inc()
            if record.state == JobState.FAILED and record.error is not None:
                self.failures.labels(record.error.code).inc()
            for stage, seconds in record.timings.items():
                self.stage_seconds.labels(stage).observe(seconds)
            if record.started_at and record.finished_at:
                self.job_seconds.observe(record.finished_at - record.started_at)
                self.wait_seconds.observe(max(0.0, record.started_at - record.created_at))
        self._watermark = now
        self._seen = {i: t for i, t in self._seen.items() if t >= now - 60.0}  # the next overlap
        for state, count in counts.items():
            self.jobs.labels(state).set(count)
        self.queue_depth.set(counts[JobState.QUEUED])
