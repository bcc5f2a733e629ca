"""The memory limit a run must fit in: the machine's, capped by the tightest cgroup limit on its path."""

from metricrl.training.host import cgroup_memory_limit


def _write(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_v2_limit_on_a_parent_cgroup_is_found(tmp_path):
    # a Slurm job: the limit (--mem=1G) sits on the job's cgroup, the process lives in the step's
    root = tmp_path / "cg"
    job = root / "system.slice" / "slurmstepd.scope" / "job_42"
    _write(job / "memory.max", str(1 << 30))
    _write(job / "memory.current", str(300 << 20))
    _write(job / "step_0" / "memory.max", "max")
    _write(job / "step_0" / "memory.current", str(200 << 20))
    _write(root / "memory.max", "max")  # not a file at the real root; harmless
    _write(tmp_path / "self", "0::/system.slice/slurmstepd.scope/job_42/step_0\n")
    assert cgroup_memory_limit(str(tmp_path / "self"), str(root)) == (1 << 30, 300 << 20)


def test_v1_takes_the_tightest_limit_and_ignores_unlimited(tmp_path):
    root = tmp_path / "cg"
    outer = root / "memory" / "slurm" / "uid_0" / "job_7"
    _write(outer / "memory.limit_in_bytes", str(8 << 30))
    _write(outer / "memory.usage_in_bytes", str(1 << 30))
    inner = outer / "step_batch"
    _write(inner / "memory.limit_in_bytes", str(2 << 30))
    _write(inner / "memory.usage_in_bytes", str(1 << 29))
    _write(root / "memory" / "memory.limit_in_bytes", "9223372036854771712")  # v1's "unlimited"
    _write(root / "memory" / "memory.usage_in_bytes", "123")
    _write(tmp_path / "self", "5:cpu,cpuacct:/slurm/uid_0/job_7/step_batch\n"
                              "4:memory:/slurm/uid_0/job_7/step_batch\n")
    assert cgroup_memory_limit(str(tmp_path / "self"), str(root)) == (2 << 30, 1 << 29)


def test_no_limit_anywhere_is_none(tmp_path):
    root = tmp_path / "cg"
    _write(root / "memory" / "memory.limit_in_bytes", "9223372036854771712")
    _write(root / "memory" / "memory.usage_in_bytes", "1")
    _write(tmp_path / "self", "4:memory:/\n0::/\n")
    assert cgroup_memory_limit(str(tmp_path / "self"), str(root)) is None
    assert cgroup_memory_limit(str(tmp_path / "missing"), str(root)) is None
