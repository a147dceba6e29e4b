"""Where the suite's time goes: ``python -m pytest -p tests.census [--census-json PATH]``.

A pytest plugin, loaded only when asked for. For every test, in the process that runs it
(an xdist worker, or the one process of ``-n 0``), it records:

- its wall time and its own CPU time;
- the CPU time of the fresh processes it started and waited for (``RUSAGE_CHILDREN``:
  the command-line, fault, device, notebook and import-order tests' interpreters);
- from JAX's monitoring events, the programs XLA compiled for it, the seconds of backend
  compile, of lowering to MLIR and of tracing, and the persistent-cache hits.

Each process also reports the CPU it spent before its first test (its imports and the
collection). At the end the controller prints the totals and the heaviest files and, with
``--census-json``, writes every record as JSON. The figures it printed for the suite are in
benchmarks/README.md ("The test suite's time").
"""

from __future__ import annotations

import collections
import json
import resource
import time

import pytest
from jax import monitoring

# jax's event names (jax/_src/dispatch.py, pxla.py, compiler.py)
COMPILE = "/jax/core/compile/backend_compile_duration"
LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
TRACE = "/jax/core/compile/jaxpr_trace_duration"
CACHE_HIT = "/jax/compilation_cache/cache_hits"
EVENTS = ("programs", "compile", "lower", "trace", "hits")  # what Counters sums
FIELDS = ("wall", "cpu", "children_cpu", *EVENTS)


class Counters:
    """JAX's compile events in this process, summed since it started listening."""

    def __init__(self) -> None:
        self.totals: collections.defaultdict[str, float] = collections.defaultdict(float)

    def listen(self) -> None:
        monitoring.register_event_duration_secs_listener(self._duration)
        monitoring.register_event_listener(self._event)

    def _duration(self, event: str, duration_secs: float, **_: str | int) -> None:
        if event == COMPILE:
            self.totals["programs"] += 1
            self.totals["compile"] += duration_secs
        elif event == LOWER:
            self.totals["lower"] += duration_secs
        elif event == TRACE:
            self.totals["trace"] += duration_secs

    def _event(self, event: str, **_: str | int) -> None:
        if event == CACHE_HIT:
            self.totals["hits"] += 1


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def summary(records: list[dict], startup: list[float], wall: float, workers: int) -> dict:
    """Totals over `records` (one per test), per category and per test file."""
    totals = {field: sum(record[field] for record in records) for field in FIELDS}
    totals["startup_cpu"] = sum(startup)
    totals["other_cpu"] = totals["cpu"] - totals["compile"] - totals["lower"] - totals["trace"]
    totals["all_cpu"] = totals["startup_cpu"] + totals["cpu"] + totals["children_cpu"]
    files: dict[str, dict[str, float]] = collections.defaultdict(
        lambda: dict.fromkeys(("tests", *FIELDS), 0.0)
    )
    for record in records:
        counter = files[record["nodeid"].split("::")[0]]
        counter["tests"] += 1
        for field in FIELDS:
            counter[field] += record[field]
    return {
        "tests": len(records),
        "workers": workers,
        "wall": wall,
        "totals": totals,
        "files": {name: dict(counter) for name, counter in files.items()},
    }


def table(census: dict, heaviest: int = 15) -> str:
    t = census["totals"]
    cores = max(census["workers"], 1)
    lines = [
        f"census: {census['tests']} tests in {census['wall']:.0f} s, "
        f"{census['workers'] or 'no'} xdist workers",
        "  CPU-s  where",
        f"  {t['startup_cpu']:5.0f}  start-up and collection, every process",
        f"  {t['cpu']:5.0f}  the tests' own",
        f"  {t['compile']:5.0f}    XLA backend compile: {t['programs']:.0f} programs, "
        f"{t['hits']:.0f} persistent-cache hits",
        f"  {t['lower']:5.0f}    lowering to MLIR",
        f"  {t['trace']:5.0f}    tracing",
        f"  {t['other_cpu']:5.0f}    the rest: running programs, reference code, Python",
        f"  {t['children_cpu']:5.0f}  the fresh processes the tests started",
        f"  {t['all_cpu']:5.0f}  in all: {t['all_cpu'] / cores:.0f} s on each of {cores} cores"
        if cores > 1
        else f"  {t['all_cpu']:5.0f}  in all",
        "heaviest files (CPU-s, their own + their fresh processes'; programs compiled):",
    ]
    ranked = sorted(
        census["files"].items(), key=lambda item: -(item[1]["cpu"] + item[1]["children_cpu"])
    )
    for name, f in ranked[:heaviest]:
        lines.append(
            f"  {f['cpu']:6.1f} + {f['children_cpu']:6.1f}  {f['programs']:5.0f}  "
            f"{f['tests']:4.0f} tests  {name}"
        )
    return "\n".join(lines)


class Census:
    def __init__(self, config: pytest.Config) -> None:
        self.config = config
        self.counters = Counters()
        self.counters.listen()
        self.records: list[dict] = []
        self.startup: list[float] = []
        self.workers = 0
        self.started = time.perf_counter()
        self.startup_cpu: float | None = None

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(self, item, nextitem):
        if self.startup_cpu is None:
            self.startup_cpu = time.process_time()
        before = dict(self.counters.totals)
        wall, cpu, children = time.perf_counter(), time.process_time(), _children_cpu()
        yield
        record = {
            "nodeid": item.nodeid,
            "wall": time.perf_counter() - wall,
            "cpu": time.process_time() - cpu,
            "children_cpu": _children_cpu() - children,
        }
        for field in EVENTS:
            record[field] = self.counters.totals[field] - before.get(field, 0)
        self.records.append(record)

    def pytest_sessionfinish(self, session):
        startup = time.process_time() if self.startup_cpu is None else self.startup_cpu
        if hasattr(self.config, "workeroutput"):  # an xdist worker: to the controller
            own = {"records": self.records, "startup": startup}
            self.config.workeroutput["census"] = json.dumps(own)
        elif self.workers == 0:  # `-n 0`: this process ran the tests
            self.startup.append(startup)

    def pytest_testnodedown(self, node, error):
        output = getattr(node, "workeroutput", {}).get("census")
        if output is not None:
            self.workers += 1
            received = json.loads(output)
            self.records.extend(received["records"])
            self.startup.append(received["startup"])

    def pytest_terminal_summary(self, terminalreporter):
        if hasattr(self.config, "workeroutput"):
            return
        census = summary(
            self.records, self.startup, time.perf_counter() - self.started, self.workers
        )
        terminalreporter.write_line(table(census))
        path = self.config.getoption("census_json")
        if path:
            census["records"] = self.records
            with open(path, "w") as file:
                json.dump(census, file, indent=1)
            terminalreporter.write_line(f"census: wrote {path}")


def pytest_addoption(parser):
    parser.addoption("--census-json", default=None, help="tests.census: write its records here")


def pytest_configure(config):
    config.pluginmanager.register(Census(config), "pgjax-census")
