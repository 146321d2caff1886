"""The uvicorn and Ray Serve engines side by side: answers per second, CPU per answer, memory.

    python -m bench.engines --bundle service/default_bundle --out reports/service/engines.json

Starts both servers on loopback at once (``larpose serve`` with one worker, and ``larpose serve
--engine ray --replicas R``; one onnxruntime thread per worker or replica) and loads them in
seeded, shuffled, interleaved rounds: each round runs every (engine, concurrency) case once for
`round_s` seconds (bench.http_load.run_level, closed loop, POST /v1/localize). Per case it sums
the answers, the wall time and the CPU seconds the engine's whole process tree spent (psutil:
every process the server started, Ray's head processes, proxy and replicas included), so the
CPU per answer stays meaningful on a machine other jobs share; answers/s are of the wall clock.
Memory: RSS of every process of each tree, idle after warm-up and after the load, by role
(uvicorn server; Ray replica, proxy, controller, head processes). Prints a table, writes JSON.
Nothing is asserted.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import statistics
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import psutil

from bench.http_load import LOOPBACK, LevelResult, ServerProcess, run_level
from larpose.bundle import load_manifest
from larpose.fsio import atomic_write_json


@dataclass(frozen=True)
class EngineServer:
    """The ``larpose serve`` flags of one engine (duck-types bench.http_load.ServerSettings.argv)."""

    name: str
    bundle_dir: Path
    engine_flags: tuple[str, ...]
    warmup_runs: int = 2

    def argv(self, port: int) -> list[str]:
        return [sys.executable, "-m", "larpose.cli", "serve", "--bundle", str(self.bundle_dir), "--host", LOOPBACK,
                "--port", str(port), "--threads", "1", "--warmup-runs", str(self.warmup_runs),
                "--log-level", "warning", *self.engine_flags]


@dataclass(frozen=True)
class EnginesConfig:
    replicas: int = 2
    concurrencies: tuple[int, ...] = (1, 2, 4)
    rounds: int = 5
    round_s: float = 4.0
    iterations: int = 1
    seed: int = 0
    engines: tuple[str, ...] = ("uvicorn", "ray")


def _tree(pid: int) -> list[psutil.Process]:
    root = psutil.Process(pid)
    return [root, *root.children(recursive=True)]


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of the process and every live descendant."""
    total = 0.0
    for proc in _tree(pid):
        try:
            times = proc.cpu_times()
            total += times.user + times.system
        except psutil.NoSuchProcess:
            pass
    return total


def _role(proc: psutil.Process) -> str:
    """What a process of a server's tree is: replica, proxy, controller, or head (Ray's own daemons)."""
    try:
        title = " ".join(proc.cmdline()) or proc.name()
    except psutil.Error:
        return "gone"
    for marker, role in (("ServeReplica", "replica"), ("ProxyActor", "proxy"), ("ServeController", "controller"),
                         ("larpose.cli serve", "server")):
        if marker in title:
            return role
    return "ray head"


def _memory(pid: int) -> dict[str, Any]:
    """{role: {"processes", "rss_bytes"}} and the total of a server's tree."""
    roles: dict[str, dict[str, int]] = {}
    for proc in _tree(pid):
        try:
            rss = proc.memory_info().rss
        except psutil.NoSuchProcess:
            continue
        entry = roles.setdefault(_role(proc), {"processes": 0, "rss_bytes": 0})
        entry["processes"] += 1
        entry["rss_bytes"] += rss
    return {"roles": roles, "total_rss_bytes": sum(r["rss_bytes"] for r in roles.values())}


@dataclass
class Case:
    engine: str
    concurrency: int
    answers: int = 0
    errors: int = 0
    overloaded_503: int = 0
    wall_s: float = 0.0
    cpu_s: float = 0.0
    latency_p50_ms: list[float] = field(default_factory=list)
    """Each round's median latency of 200 answers."""

    def summary(self) -> dict[str, Any]:
        return {"engine": self.engine, "concurrency": self.concurrency, "answers": self.answers,
                "overloaded_503": self.overloaded_503, "errors": self.errors,
                "answers_per_s": self.answers / self.wall_s, "cpu_ms_per_answer": 1e3 * self.cpu_s / self.answers,
                "latency_p50_ms": statistics.median(self.latency_p50_ms), "rounds": len(self.latency_p50_ms)}


def main(config: EnginesConfig, bundle_dir: Path, out_json: Path, body: bytes, content_type: str) -> dict[str, Any]:
    engines = [e for e in (EngineServer("uvicorn", bundle_dir, ("--workers", "1")),
                           EngineServer(f"ray x{config.replicas}", bundle_dir,
                                        ("--engine", "ray", "--replicas", str(config.replicas))))
               if e.name.split()[0] in config.engines]
    cases = {(e.name, c): Case(e.name, c) for e in engines for c in config.concurrencies}
    rng = random.Random(config.seed)
    logs = Path(tempfile.mkdtemp(prefix="larpose-engines-"))
    result: dict[str, Any] = {"config": asdict(config), "bundle": str(bundle_dir), "cpus": psutil.cpu_count(),
                              "load_average_start": list(psutil.getloadavg()), "engines": {}}
    servers = {e.name: ServerProcess(e, logs / f"{e.name.replace(' ', '_')}.log", ready_timeout_s=300) for e in engines}
    try:
        for name, server in servers.items():
            server.__enter__()
            result["engines"][name] = {"argv": server.settings.argv(server.port)[3:], "startup_s": server.startup_s}
        time.sleep(2.0)  # let the other server's start-up settle
        for name, server in servers.items():
            result["engines"][name]["memory_idle"] = _memory(server.pid)
        order = list(cases)
        for r in range(config.rounds):
            rng.shuffle(order)
            for key in order:
                server, case = servers[key[0]], cases[key]
                cpu_before, t0 = _cpu_s(server.pid), time.perf_counter()
                level: LevelResult = asyncio.run(run_level(server.base_url, body, content_type, config.iterations,
                                                           case.concurrency, config.round_s, 10_000, progress=False))
                case.wall_s += time.perf_counter() - t0
                case.cpu_s += _cpu_s(server.pid) - cpu_before
                case.answers += level.ok
                case.overloaded_503 += level.overloaded_503
                case.errors += sum(level.other_errors.values())
                if level.latency is not None:
                    case.latency_p50_ms.append(level.latency.p50_ms)
            print(f"round {r + 1}/{config.rounds} done", file=sys.stderr)
        for name, server in servers.items():
            result["engines"][name]["memory_after_load"] = _memory(server.pid)
    finally:
        for server in servers.values():
            server.stop()
    result["cases"] = [cases[k].summary() for k in sorted(cases)]
    result["load_average_end"] = list(psutil.getloadavg())
    atomic_write_json(out_json, result)
    return result


def _print(result: dict[str, Any]) -> None:
    print(f"{'engine':<10} {'c':>2} {'answers/s':>10} {'CPU ms/answer':>14} {'p50 ms':>8} {'503':>5}")
    for case in result["cases"]:
        print(f"{case['engine']:<10} {case['concurrency']:>2} {case['answers_per_s']:>10.1f} "
              f"{case['cpu_ms_per_answer']:>14.2f} {case['latency_p50_ms']:>8.2f} {case['overloaded_503']:>5}")
    for name, engine in result["engines"].items():
        roles = engine["memory_after_load"]["roles"]
        parts = ", ".join(f"{role} {v['processes']} x {v['rss_bytes'] / v['processes'] / 2**20:.0f} MiB"
                          for role, v in sorted(roles.items()))
        print(f"{name}: started in {engine['startup_s']:.1f} s; RSS after load {parts}; "
              f"total {engine['memory_after_load']['total_rss_bytes'] / 2**20:.0f} MiB")


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.engines", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("service/default_bundle"))
    parser.add_argument("--image", type=Path, default=None, help="PNG to send (default: the bundle's first sample)")
    parser.add_argument("--out", type=Path, default=Path("reports/service/engines.json"))
    parser.add_argument("--replicas", type=int, default=EnginesConfig.replicas)
    parser.add_argument("--concurrency", type=int, nargs="+", default=list(EnginesConfig.concurrencies))
    parser.add_argument("--rounds", type=int, default=EnginesConfig.rounds)
    parser.add_argument("--round-s", type=float, default=EnginesConfig.round_s)
    parser.add_argument("--iterations", type=int, default=EnginesConfig.iterations)
    parser.add_argument("--engines", nargs="+", choices=("uvicorn", "ray"), default=list(EnginesConfig.engines))
    args = parser.parse_args(argv)
    image = args.image or args.bundle / load_manifest(args.bundle, verify=False).samples[0].file
    config = EnginesConfig(replicas=args.replicas, concurrencies=tuple(args.concurrency), rounds=args.rounds,
                           round_s=args.round_s, iterations=args.iterations, engines=tuple(args.engines))
    _print(main(config, args.bundle, args.out, image.read_bytes(), "image/png"))
    print(json.dumps({"out": str(args.out)}))
    return 0


if __name__ == "__main__":
    sys.exit(cli())
