"""The operator's page under load: E-STOP click latency, the socket's e-stop with browsers
streaming the camera view, and the daemon's CPU with the page open.

The daemon runs as a subprocess on ``config/sim.toml`` (rendered frames, the real localiser;
in-process mock devices, as bench/estop_latency.py) with a ``[web]`` table on a free port.
Browsers are Debian's chromium driven by Playwright (``/usr/bin/chromium``, headless).

1. **Click → ESTOPPED**: a cycle is started over the socket, the bench waits a random
   0.3–1.5 s (the rig moving), then clicks E-STOP on the page; measured from just before the
   click to the latch (``latched.t``) and to the last device's acknowledgement (the reply's
   ``t_ack``; CLOCK_MONOTONIC, shared with the daemon). Then reset and abort over the socket.
2. **Socket e-stop, 0 vs 5 browsers**: bench/estop_latency.py's rounds (line written → every
   device acked), first with no page open, then with 5 pages polling status and the camera
   view; the ratio of the medians and p99s. Then the same with 5 page-like HTTP clients in
   another process and no browser: the daemon's share of the cost apart from chromium's
   own CPU on the same two cores.
3. **CPU**: the daemon's user+system CPU (``/proc/PID/stat``) over ``--cpu-s`` seconds,
   idle, with 1 page open and with 5.

    python bench/web_bench.py [--clicks 100] [--rounds 30] [--cpu-s 10] [--nice-browsers 10]

Ends by itself; SIGINT/SIGTERM end it at once (the browsers and the daemon are stopped).
A round that fails (a refused start or reset) is counted, not waited on.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

from estop_latency import pct, reset, rounds, start_daemon, wait_state

from rigd import config as cfgmod
from rigd.client import RigClient
from rigd.errors import CommandError
from rigd.mocks.sim import with_mock_devices

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def bench_config(tmp: Path, port: int) -> Path:
    data = tomllib.loads(cfgmod.embedded_path("sim.toml").read_text())
    data["plan"].update(velocity_scale=1.0, acceleration_scale=1.0)
    data["sim"]["charge_time_s"] = 0.5
    data = with_mock_devices(data)
    data["daemon"]["log_level"] = "error"
    data["web"] = {"port": port}
    path = tmp / "bench.toml"
    path.write_text(cfgmod.dump_toml(data))
    return path


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of ``pid``."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def cpu_share(pid: int, seconds: float) -> float:
    """The daemon's CPU over ``seconds`` of wall time, in % of one core."""
    c0, t0 = cpu_s(pid), time.monotonic()
    await asyncio.sleep(seconds)
    return 100 * (cpu_s(pid) - c0) / (time.monotonic() - t0)


async def clicks(sock: str, page: Any, n: int
                 ) -> tuple[list[float], list[float], list[float], list[str]]:
    rng = random.Random(11)
    in_page: list[float] = []
    to_latch: list[float] = []
    to_acked: list[float] = []
    failed: list[str] = []
    async with RigClient(sock) as c:
        for _ in range(n):
            await wait_state(c, {"IDLE"}, 60)
            try:
                await c.call("start")
            except CommandError as exc:
                failed.append(f"start refused: {exc.code}")
                await asyncio.sleep(0.5)
                continue
            await asyncio.sleep(rng.uniform(0.3, 1.5))
            async with page.expect_response(lambda r: r.url.endswith("/api/estop"),
                                            timeout=10000) as info:
                t_click = time.monotonic()
                await page.click("#estop")
            reply = await (await info.value).json()
            await page.wait_for_function("() => document.body.dataset.estopMs !== undefined")
            in_page.append(float(await page.evaluate(
                "() => { const v = document.body.dataset.estopMs; "
                "delete document.body.dataset.estopMs; return v; }")))
            st = await c.call("status")
            latch = st["latched"]
            if latch is None or latch["kind"] != "estop":
                failed.append(f"not latched: {st['state']}")
                continue
            to_latch.append((latch["t"] - t_click) * 1e3)
            to_acked.append((max(reply["t_ack"].values()) - t_click) * 1e3)
            if (await reset(c, failed)).get("held"):
                await c.call("abort")
    return in_page, to_latch, to_acked, failed


def http_pollers(url: str, n: int, stop_at: float, nice: int) -> None:
    """``n`` page-like HTTP clients without a browser (status and the camera view five
    times a second, history and plots every 2 s): the daemon's share of 5 browsers."""
    import aiohttp

    if nice:
        os.nice(nice)

    async def one() -> None:
        key = ""
        tick = 0
        async with aiohttp.ClientSession() as http:
            while time.monotonic() < stop_at:
                async with http.get(url + "/api/status") as r:
                    await r.read()
                async with http.get(url + "/frame.jpg", params={"after": key}) as r:
                    await r.read()
                    key = r.headers.get("X-Frame-Key", key)
                if tick % 10 == 0:
                    for path in ("/api/history", "/api/plots"):
                        async with http.get(url + path) as r:
                            await r.read()
                tick += 1
                await asyncio.sleep(0.2)

    async def main() -> None:
        await asyncio.gather(*(one() for _ in range(n)), return_exceptions=True)

    asyncio.run(main())


async def open_pages(browser: Any, url: str, n: int) -> list[Any]:
    pages = []
    for _ in range(n):
        p = await browser.new_page()
        await p.goto(url + "/")
        pages.append(p)
    return pages


async def run(args: argparse.Namespace, sock: str, url: str, pid: int) -> None:
    from playwright.async_api import async_playwright

    if args.nice_browsers:
        os.nice(args.nice_browsers)  # the driver and chromium inherit it; the daemon does not
    async with async_playwright() as pw:
        browser = await pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            idle = await cpu_share(pid, args.cpu_s)
            pages = await open_pages(browser, url, 1)
            one = await cpu_share(pid, args.cpu_s)
            in_page, to_latch, to_acked, failed = await clicks(sock, pages[0], args.clicks)
            await wait_state_idle(sock)
            base, _, _, _ = await rounds(sock, args.rounds)
            pages += await open_pages(browser, url, 4)
            five = await cpu_share(pid, args.cpu_s)
            loaded, _, _, _ = await rounds(sock, args.rounds)
            for p in pages:
                await p.close()
            polled = await polled_rounds(sock, url, args)
        finally:
            await browser.close()
    print(f"web bench: in-process mock devices, rendered frames, {os.cpu_count()} CPUs")
    print(f"{'measure':<52} {'n':>4} {'p50':>8} {'p99':>8} {'max':>8}")
    for name, xs in [("in the page: click event -> reply (ms)", in_page),
                     ("Playwright click -> ESTOPPED latched (ms)", to_latch),
                     ("click -> every device acked (ms)", to_acked),
                     ("socket estop, 0 browsers: line -> acked (ms)", base),
                     ("socket estop, 5 browsers streaming (ms)", loaded),
                     ("socket estop, 5 HTTP pollers, no browser (ms)", polled)]:
        print(f"{name:<52} {len(xs):4d} {statistics.median(xs):8.3f} {pct(xs, 99):8.3f} "
              f"{max(xs):8.3f}")
    ratio = statistics.median(loaded) / statistics.median(base)
    p99 = pct(loaded, 99) / pct(base, 99)
    print(f"5 browsers / 0 browsers: median x{ratio:.2f}, p99 x{p99:.2f} "
          f"(browsers at nice {args.nice_browsers})")
    print(f"daemon CPU (% of one core, idle rig, {args.cpu_s:.0f} s): no page {idle:.1f}, "
          f"1 page {one:.1f}, 5 pages {five:.1f}")
    if failed:
        print(f"failed or refused rounds: {len(failed)} (e.g. {failed[:2]})")


async def polled_rounds(sock: str, url: str, args: argparse.Namespace) -> list[float]:
    """The socket's e-stop rounds while 5 page-like HTTP clients poll (another process)."""
    import multiprocessing as mp

    proc = mp.get_context("spawn").Process(
        target=http_pollers, args=(url, 5, time.monotonic() + 3600, args.nice_browsers),
        daemon=True)
    proc.start()
    try:
        await asyncio.sleep(2.0)
        xs, _, _, _ = await rounds(sock, args.rounds)
        return xs
    finally:
        proc.terminate()


async def wait_state_idle(sock: str) -> None:
    async with RigClient(sock) as c:
        await wait_state(c, {"IDLE"}, 60)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--clicks", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--cpu-s", type=float, default=10.0)
    ap.add_argument("--nice-browsers", type=int, default=0,
                    help="run the browsers (and this bench) at this niceness: as if they "
                    "were on another machine, not competing with the daemon for the CPU")
    args = ap.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(130))
    children: list[subprocess.Popen[bytes]] = []
    with tempfile.TemporaryDirectory(prefix="rigd-web-bench-") as tmpd:
        tmp = Path(tmpd)
        try:
            port = free_port()
            sock = start_daemon(tmp, bench_config(tmp, port), children)
            asyncio.run(run(args, sock, f"http://127.0.0.1:{port}", children[0].pid))
        except KeyboardInterrupt:
            return 130
        finally:
            for proc in reversed(children):
                proc.terminate()
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
    return 0


if __name__ == "__main__":
    sys.exit(main())
