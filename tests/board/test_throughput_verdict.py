"""bench/throughput.py judges the frame-path goal on frames/s only when the machine was idle, and says
why it did not otherwise; its ratios are per round, against the same round's baseline."""

from __future__ import annotations

import threading

from bench.machine_load import LoadReport, MachineLoad
from bench.throughput import GOAL_ROW, XXH3_ROW, adjacent_ratio, print_verdict, spread


def _wall(goal: float) -> dict[str, list[float]]:
    return {GOAL_ROW: [goal - 0.01, goal, goal + 0.02], XXH3_ROW: [0.89, 0.90, 0.91]}


def test_the_verdict_is_withheld_on_a_busy_machine_and_given_at_idle(capsys):
    idle = LoadReport(load_start=0.3, load_end=1.4, others_cores=0.05, cores=2)
    busy = LoadReport(load_start=0.4, load_end=9.0, others_cores=1.3, cores=2)
    print_verdict(_wall(0.97), [idle, idle], 0.95)
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].endswith(": met") and "median 0.970" in lines[0]
    assert lines[1].endswith(": NOT met")  # the xxh3_64 row at 0.90
    print_verdict(_wall(0.97), [idle, busy], 0.95)
    out = capsys.readouterr().out
    assert out.count("not judged: load 0.4 at start, other processes used 1.30 cores") == 2
    assert LoadReport(3.5, 3.0, 0.0, 2).idle is False  # busy before it began


def test_a_rate_is_judged_against_the_baselines_measured_next_to_it_and_spread_is_the_quartiles():
    assert adjacent_ratio(95.0, 90.0, 110.0) == 0.95  # the machine sped up during the row: both count
    assert spread([1.0, 2.0, 3.0, 4.0, 5.0]) == (3.0, 2.0, 4.0)
    assert spread([0.9]) == (0.9, 0.9, 0.9)


def test_machine_load_reads_the_kernels_counters():
    with MachineLoad() as load:
        sum(range(200_000))
    report = load.report
    assert report.cores >= 1 and report.load_start >= 0.0
    assert report.others_cores is None or report.others_cores >= 0.0
    assert "load average" in report.describe()


def test_thread_cpu_names_python_threads_by_their_name_and_counts_their_cpu():
    from bench import thread_cpu

    before = thread_cpu.snapshot()
    seen = {}

    def busy() -> None:
        sum(range(3_000_000))  # ~0.1 s of CPU, well above the kernel's 10 ms tick
        seen["after"] = thread_cpu.snapshot()  # while this thread is alive

    worker = threading.Thread(target=busy, name="frame-check_3")
    worker.start()
    worker.join(60)
    spent = thread_cpu.spent(before, seen["after"])
    assert spent["frame-check"] > 0.0 and "MainThread" in spent
