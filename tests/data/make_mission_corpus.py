"""Write the mission-file fuzz corpus: tests/data/missions_fuzz/*.toml and its INDEX.json.

    python tests/data/make_mission_corpus.py [OUT_DIR]   # rewrites the corpus (deterministic, seed 14)

Every bundled mission (config/missions) is mutated. Each file's label says, by construction
(never by asking the validator), what ``swarmgcs check`` must answer:

- ``bad``: a mutation that no valid mission can hold: a number made non-finite, huge (±1e9, beyond
  every bound of the schema), or of the wrong type; a string made empty, a wildcard, too long or a
  number; an unknown key; a table replaced by a scalar; the name removed; and the hostile values of
  issue 14 (altitude -50 m or 1e9 m, a 5000-character name, an empty or wildcard Zenoh prefix,
  2000 vehicles, P = 1e-300·I, a settle hold as long as the mission, 5000 nested brackets,
  bytes that are not UTF-8), and a climb so long that the take-off gate could never open.
- ``ok``: a benign change of a bundled mission (altitude up to 10 m, fleet seed, description, simulator speed,
  durations, α within a few tens of per cent) re-serialised: ``check`` must accept it.
- ``any``: a mutation whose validity depends on where it lands (a truncated file, flipped bytes,
  a deleted or duplicated line, a removed key that has a default): ``check`` must answer 0 or 2,
  never crash or hang.
"""

from __future__ import annotations

import json
import math
import random
import shutil
import sys
import tomllib
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
SEEDS = sorted((REPO / "config" / "missions").glob("*.toml"))
OUT = HERE / "missions_fuzz"

# string keys whose every value (even "" or "*") is a valid mission: mutated only as "any"
# (mavlink_key_file: with [security] create_key = true nearly any string is a file name to create)
FREE_STRINGS = {"description", "username", "password", "ca_file", "mavlink_key_file"}
BAD_NUMBERS: list[Any] = [math.nan, math.inf, -math.inf, 1e9, -1e9, "12", True]
BAD_STRINGS: list[Any] = ["", "*", "a/**", "#", "x" * 1200, 7, ["a"]]


# ------------------------------------------------------------------------------------ TOML out
def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(type(v).__name__)


def dump(data: dict[str, Any]) -> str:
    """Top-level scalars, one [table] per dict (nested dicts inline), [[array]] per list of dicts."""
    lines = [f"{k} = {_value(v)}" for k, v in data.items() if not isinstance(v, dict) and not _aot(v)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]", *(f"{kk} = {_value(vv)}" for kk, vv in v.items())]
    for k, v in data.items():
        if _aot(v):
            for item in v:
                lines += ["", f"[[{k}]]", *(f"{kk} = {_value(vv)}" for kk, vv in item.items())]
    return "\n".join(lines) + "\n"


def _aot(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


# ------------------------------------------------------------------------------------ mutations
Path_ = tuple[str | int, ...]


def leaves(data: Any, path: Path_ = ()) -> list[tuple[Path_, Any]]:
    """Every scalar leaf (path, value), lists descended into."""
    if isinstance(data, dict):
        return [x for k, v in data.items() for x in leaves(v, (*path, k))]
    if isinstance(data, list):
        return [x for i, v in enumerate(data) for x in leaves(v, (*path, i))]
    return [(path, data)]


def tables(data: Any, path: Path_ = ()) -> list[Path_]:
    out: list[Path_] = []
    if isinstance(data, dict):
        if path:
            out.append(path)
        for k, v in data.items():
            out += tables(v, (*path, k))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            out += tables(v, (*path, i))
    return out


def setp(data: Any, path: Path_, value: Any) -> None:
    for p in path[:-1]:
        data = data[p]
    data[path[-1]] = value


def delp(data: Any, path: Path_) -> None:
    for p in path[:-1]:
        data = data[p]
    del data[path[-1]]


def dotted(path: Path_) -> str:
    return "".join(f"[{p}]" if isinstance(p, int) else ("." if i else "") + p for i, p in enumerate(path))


def mutate_seed(name: str, text: str, rng: random.Random) -> list[tuple[str, str | bytes, str]]:
    """(mutation, file content, label) for one seed mission."""
    base = tomllib.loads(text)
    out: list[tuple[str, str | bytes, str]] = []

    def copy() -> dict[str, Any]:
        return tomllib.loads(text)

    all_leaves = leaves(base)
    nums = [(p, v) for p, v in all_leaves if isinstance(v, int | float) and not isinstance(v, bool)]
    strs = [(p, v) for p, v in all_leaves if isinstance(v, str) and p[-1] not in FREE_STRINGS]
    for p, _ in rng.sample(nums, min(6, len(nums))):
        d, bad = copy(), rng.choice(BAD_NUMBERS)
        setp(d, p, bad)
        out.append((f"{dotted(p)} = {_value(bad)[:20]}", dump(d), "bad"))
    for p, _ in rng.sample(strs, min(3, len(strs))):
        d, bad = copy(), rng.choice(BAD_STRINGS)
        setp(d, p, bad)
        out.append((f"{dotted(p)} = {_value(bad)[:20]}", dump(d), "bad"))
    d = copy()
    t = rng.choice(tables(d))
    node: Any = d
    for q in t:
        node = node[q]
    node["no_such_key"] = 1.0
    out.append((f"{dotted(t)}.no_such_key (unknown key)", dump(d), "bad"))
    d = copy()
    top = rng.choice([k for k, v in d.items() if isinstance(v, dict)])
    d[top] = 3
    out.append((f"{top} = 3 (table as a scalar)", dump(d), "bad"))
    d = copy()
    del d["name"]
    out.append(("name removed", dump(d), "bad"))
    # benign changes: still a valid mission
    for k in range(3):
        d = copy()
        what = []
        ctl = d.setdefault("control", {})
        if "altitude_m" in ctl:
            # up to 10 m: a higher climb can keep the take-off gate closed for good on the
            # missions whose target circles near the fleet (then check refuses it, exit 2)
            ctl["altitude_m"] = round(rng.uniform(4.0, 10.0), 2)
            what.append("altitude_m")
        d.setdefault("fleet", {})["seed"] = rng.randrange(0, 10_000)
        d["description"] = rng.choice(["", "Fuzz: ünïcödé ✓", "x" * 200, 'quote " and \\ backslash'])
        if "sitl" in d:
            d["sitl"]["speed"] = round(rng.uniform(1.0, 8.0), 2)
        if "duration_s" in ctl:
            ctl["duration_s"] = round(ctl["duration_s"] * rng.uniform(1.0, 1.3), 2)
        cap = d.setdefault("capture", {})
        cap["alpha"] = round(cap.get("alpha", 11.57) * rng.uniform(0.8, 1.2), 3)
        what += ["fleet.seed", "description", "sitl.speed", "control.duration_s", "capture.alpha"]
        out.append((f"benign {k}: " + ", ".join(what), dump(d), "ok"))
    # validity depends on where it lands
    raw = text.encode()
    cut = rng.randrange(1, len(raw))
    out.append((f"truncated at byte {cut}", raw[:cut], "any"))
    b = bytearray(raw)
    for _ in range(3):
        b[rng.randrange(len(b))] = rng.randrange(32, 127)
    out.append(("3 bytes replaced", bytes(b), "any"))
    lines = text.splitlines(keepends=True)
    i = rng.randrange(len(lines))
    out.append((f"line {i + 1} deleted", "".join(lines[:i] + lines[i + 1 :]), "any"))
    i = rng.randrange(len(lines))
    out.append((f"line {i + 1} duplicated", "".join(lines[: i + 1] + lines[i:]), "any"))
    d = copy()
    p = rng.choice([p for p, _ in all_leaves if p[0] != "name"])
    while len(p) > 1 and isinstance(p[-1], int):
        p = p[:-1]
    delp(d, p)
    out.append((f"{dotted(p)} removed", dump(d), "any"))
    return out


def hostile(quick: str) -> list[tuple[str, str | bytes, str]]:
    """The values of issue 14 that check used to accept, on the quickstart mission."""
    def sub(old: str, new: str) -> str:
        assert old in quick, old
        return quick.replace(old, new, 1)

    return [
        ("altitude_m = -50", sub("altitude_m = 5.0", "altitude_m = -50.0"), "bad"),
        ("altitude_m = 1e9", sub("altitude_m = 5.0", "altitude_m = 1e9"), "bad"),
        ("altitude_m = 0", sub("altitude_m = 5.0", "altitude_m = 0.0"), "bad"),
        ("name of 5000 characters", sub('name = "quickstart"', 'name = "' + "n" * 5000 + '"'), "bad"),
        ("name with a slash", sub('name = "quickstart"', 'name = "a/b"'), "bad"),
        ("name with a wildcard", sub('name = "quickstart"', 'name = "q$*"'), "bad"),
        ("5000 nested [", 'name = "deep"\nx = ' + "[" * 5000 + "]" * 5000 + "\n", "bad"),
        ("5000 nested [ unclosed", 'name = "deep"\nx = ' + "[" * 5000 + "\n", "bad"),
        ("5000 nested inline tables", 'name = "deep"\nx = ' + "{a = " * 5000 + "1" + "}" * 5000 + "\n", "bad"),
        ("fleet.count = 2000", sub("count = 4", "count = 2000").replace("positions_enu_m", "# positions"), "bad"),
        ('zenoh.prefix = ""', quick + '\n[zenoh]\nprefix = ""\n', "bad"),
        ('zenoh.prefix = "**"', quick + '\n[zenoh]\nprefix = "**"\n', "bad"),
        ('mqtt.topic_prefix = "+"', quick + '\n[mqtt]\ntopic_prefix = "+"\n', "bad"),
        ("P = 1e-300 I", sub("P = [[0.04, 0.0], [0.0, 0.04]]", "P = [[1e-300, 0.0], [0.0, 1e-300]]"), "bad"),
        ("settle_hold_s = duration_s", sub("settle_hold_s = 10.0", "settle_hold_s = 60.0"), "bad"),
        ("settle_hold_s > duration_s", sub("settle_hold_s = 10.0", "settle_hold_s = 1e4"), "bad"),
        ("max_speed_m_s = 1e6", sub("rate_hz = 50.0", "rate_hz = 50.0\nmax_speed_m_s = 1e6"), "bad"),
        ("rate_hz = 0.5", sub("rate_hz = 50.0", "rate_hz = 0.5"), "bad"),
        ("3-D capture around a target on the ground", sub("dim = 2", "dim = 3").replace(
            "P = [[0.04, 0.0], [0.0, 0.04]]", "P = [[0.04, 0, 0], [0, 0.04, 0], [0, 0, 0.04]]"), "bad"),
        ("target 20 km away", sub("pos_enu_m = [0.0, 0.0, 5.0]", "pos_enu_m = [9000.0, 9000.0, 5.0]"), "bad"),
        ("sitl.airframe unknown", sub('airframe = "f450"', 'airframe = "no_such_frame"'), "bad"),
        ("not UTF-8", quick.encode() + b"\n# \xff\xfe\n", "bad"),
        ("a NUL byte", quick.replace("description", "descr\x00iption", 1), "bad"),
        ("empty file", "", "bad"),
        ("binary noise", bytes(range(256)) * 4, "bad"),
        # a 67 s climb at 1.5 m/s while the circling target passes 7 m from the spots every 63 s:
        # the take-off gate could never release the fleet (docs/capture.md)
        ("take-off gate never opens: altitude_m = 100", sub("altitude_m = 5.0", "altitude_m = 100.0"), "bad"),
    ]


def main(out: Path = OUT) -> None:
    """Write the corpus into ``out`` (default tests/data/missions_fuzz), replacing what is there."""
    rng = random.Random(14)
    items: list[tuple[str, str, str | bytes, str]] = []
    quick = (REPO / "config" / "missions" / "quickstart.toml").read_text()
    for k, (what, content, label) in enumerate(hostile(quick)):
        items.append((f"hostile_{k:02d}", what, content, label))
    for seed in SEEDS:
        for k, (what, content, label) in enumerate(mutate_seed(seed.stem, seed.read_text(), rng)):
            items.append((f"{seed.stem}_{k:02d}", what, content, label))
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    index: dict[str, dict[str, str]] = {}
    for stem, what, content, label in items:
        f = out / f"{stem}.toml"
        if isinstance(content, bytes):
            f.write_bytes(content)
        else:
            f.write_text(content)
        index[f.name] = {"expect": label, "mutation": what}
    (out / "INDEX.json").write_text(json.dumps(index, indent=1, ensure_ascii=False) + "\n")
    counts = {lab: sum(1 for v in index.values() if v["expect"] == lab) for lab in ("bad", "ok", "any")}
    print(f"{len(index)} files in {out}: {counts}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else OUT)
