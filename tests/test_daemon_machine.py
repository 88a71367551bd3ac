"""daemon.machine.steal_s: the eighth value of /proc/stat's first line, in seconds; 0.0 where absent."""
from __future__ import annotations

import os

from daemon.machine import steal_s


def test_steal_is_read_from_the_cpu_line_in_seconds(tmp_path):
    stat = tmp_path / "stat"
    ticks = os.sysconf("SC_CLK_TCK")
    stat.write_text(f"cpu  4685326 0 213753 4869825 15181 0 15824 {3 * ticks} 0 0\ncpu0 1 2 3 4 5 6 7 8 0 0\n")
    assert steal_s(str(stat)) == 3.0


def test_a_missing_file_or_field_gives_zero(tmp_path):
    assert steal_s(str(tmp_path / "missing")) == 0.0
    short = tmp_path / "short"
    short.write_text("cpu  1 2 3 4\n")  # old kernels: no steal column
    assert steal_s(str(short)) == 0.0


def test_this_machine_gives_a_number():
    assert steal_s() >= 0.0
