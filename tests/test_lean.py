"""Start-up of a fleet process (issue 12): shared.lean (an agent builds its pydantic models without
importing importlib.metadata, and validation is what it was) and FLEET_RT_PRIORITY (shared.proc)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _in_fresh_python(code: str, env_extra: dict | None = None) -> dict:
    import os

    env = {k: v for k, v in os.environ.items() if k != "PYDANTIC_DISABLE_PLUGINS"}
    env.update(env_extra or {})
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


PROBE = """
import json, sys
{setup}
from shared.fleetfile import load_fleet
from shared.messages import Sense, decode
fleet = load_fleet("deploy/fleets/paper.toml")
bad = decode(Sense, b'{{"robot": 0}}')
print(json.dumps({{"metadata": "importlib.metadata" in sys.modules, "robots": len(fleet.robots), "bad": str(bad)}}))
"""


def test_the_agent_entry_point_skips_the_plugin_scan_and_validation_is_unchanged():
    plain = _in_fresh_python(PROBE.format(setup=""))
    lean = _in_fresh_python(PROBE.format(setup="import agent.__main__"))
    assert plain["metadata"] is True  # what pydantic does by itself: the reason for shared.lean
    assert lean["metadata"] is False
    assert lean["robots"] == plain["robots"] == 5
    assert lean["bad"] == plain["bad"] and "robot" in lean["bad"]


def test_any_other_name_loads_the_real_loader():
    out = _in_fresh_python("""
import json, sys
from shared.lean import skip_pydantic_plugin_scan, LOADER
assert skip_pydantic_plugin_scan()
stand_in = sys.modules[LOADER]
group = stand_in.PYDANTIC_ENTRY_POINT_GROUP   # not in the stand-in: the real module is loaded
print(json.dumps({"group": group, "real": sys.modules[LOADER] is not stand_in}))
""")
    assert out == {"group": "pydantic", "real": True}


def test_plugins_asked_for_by_the_environment_are_left_alone():
    out = _in_fresh_python("""
import json, sys
from shared.lean import skip_pydantic_plugin_scan
print(json.dumps({"installed": skip_pydantic_plugin_scan()}))
""", {"PYDANTIC_DISABLE_PLUGINS": "some_plugin"})
    assert out == {"installed": False}


# ------------------------------------------------------------------ FLEET_RT_PRIORITY (shared.proc)


def test_rt_priority_values():
    import pytest

    from shared.proc import parse_rt_priority

    assert parse_rt_priority(None) is None and parse_rt_priority("") is None and parse_rt_priority(" ") is None
    assert parse_rt_priority("1") == 1 and parse_rt_priority("99") == 99 and parse_rt_priority(" 20 ") == 20
    for bad in ("0", "100", "-1", "1.5", "high"):
        with pytest.raises(ValueError, match="FLEET_RT_PRIORITY"):
            parse_rt_priority(bad)


def _can_set_rt() -> bool:
    import os

    return hasattr(os, "sched_setscheduler") and os.geteuid() == 0


def test_a_process_started_with_an_rt_priority_runs_it_on_every_later_thread():
    """What `fleet run --rt-priority` gives each process: SCHED_RR on the loop's thread and on the
    threads started after (Zenoh's, the callbacks'), which inherit it."""
    from tests.system import require_or_skip

    require_or_skip(_can_set_rt(), "SCHED_RR needs root (or CAP_SYS_NICE)")
    out = _in_fresh_python("""
import json, os, threading
from shared.proc import ProcessContext
ProcessContext.from_env().start("probe")
seen = {}
t = threading.Thread(target=lambda: seen.update(policy=os.sched_getscheduler(0), prio=os.sched_getparam(0).sched_priority))
t.start(); t.join()
print(json.dumps({"main": [os.sched_getscheduler(0), os.sched_getparam(0).sched_priority], "thread": [seen["policy"], seen["prio"]],
                  "rr": os.SCHED_RR}))
""", {"FLEET_RT_PRIORITY": "7"})
    assert out["main"] == [out["rr"], 7] and out["thread"] == [out["rr"], 7]
