"""The stage cache under `cache/benchmark/<profile>/`: done-markers (with the commit each
stage finished at), the ledgers of stage seconds and commits, and the profile stamp that
refuses a cache written by other settings."""

from __future__ import annotations

import dataclasses
import fcntl
import json
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from tacvla import provenance
from tacvla.atomic_files import write_text_atomic
from tacvla.benchmark.profiles import Profile
from tacvla.serve.broker import PAPER_EXECUTION

STAGE_SECONDS_FILE = "stage_seconds.json"  # per profile: seconds each stage ran, all invocations
STAGE_COMMITS_FILE = "stage_commits.json"  # per profile: the commits each stage ran at, in order
NOT_RECORDED = "commit not recorded"  # a stage finished before markers held their commit


# A method's own settings: a change to them concerns that method's stages alone.
PER_METHOD_FIELDS = {
    "model_configs": "model_config",
    "model_overrides": "model_overrides",
    "learning_rates": "learning_rate",
    "ema_decays": "ema_decay",
}
# A method's settings added after caches were stamped, with the value stamps without them meant.
ADDED_METHOD_SETTINGS = {"ema_decay": None}
PROFILE_STAMP = "profile.json"
# Settings added after caches were stamped, with the default that stamps without them meant.
ADDED_SETTINGS = {"demo_perturb_std": 0.0, "lossless_video": False, "position_steps": "target"}
# A profile's fields that profiles sharing one cache may differ in (`Profile.models_from`).
SHARED_CACHE_FIELDS = {"name", "note", "execution", "models_from", "train_seed"}


def check_cache(profile: Profile, cache: Path) -> None:
    """Refuse a cache that a differently configured profile wrote rather than mix its stages
    with ours, and stamp it with our settings.

    Stages are cached by name only. Settings that concern every stage must match. Methods
    may differ (partial runs share), and so may the number of evaluation workers (it changes
    speed, not results) and the open-loop frame count and held-out demonstrations (they feed
    only the fit, which checks its own count); under the per-task protocol every stage
    belongs to one task, so runs over different task subsets share a cache too. A method's
    own settings (config, overrides, learning rate) may change as long as the cache holds
    no stage of that method; otherwise the error names the folders to delete.

    A profile evaluating another's models (`Profile.models_from`) shares that cache: its
    name, note and execution are not settings of the cache. Each execution keeps its own
    evaluation folder (`Profile.eval_stage`); the stamp holds every execution by name and
    refuses one whose name now means other settings while its folder holds episodes."""
    ignored = {"methods", "eval_workers", "fit_frames", "validation_demos", *PER_METHOD_FIELDS}
    ignored |= SHARED_CACHE_FIELDS
    if profile.protocol == "per_task":
        ignored.add("tasks")
    settings = {k: v for k, v in dataclasses.asdict(profile).items() if k not in ignored}
    settings = _without_added_defaults(settings)
    ours = _method_settings(dataclasses.asdict(profile), profile.methods)
    path = cache / PROFILE_STAMP
    stamp = _read_stamp(path, profile.methods)
    if stamp is not None and _settings_of(stamp) != _jsonable(settings):
        raise SystemExit(
            f"{cache} was written by a different `{profile.name}` configuration (see "
            f"{path}); delete it or pass another --cache-dir"
        )
    methods = {m: ADDED_METHOD_SETTINGS | e for m, e in stamp["methods"].items()} if stamp else {}
    for method, entry in ours.items():
        previous = methods.get(method)
        stages = sorted(
            p for kind in ("train", "fit", "eval") for p in cache.glob(f"{kind}*/{method}")
        )
        if previous not in (None, entry) and any(p.exists() for p in stages):
            raise SystemExit(
                f"{cache} holds {method} stages trained or evaluated with other settings "
                f"({previous}, now {entry}): delete {', '.join(map(str, stages))} to rerun "
                "them, or pass another --cache-dir"
            )
        methods[method] = entry
    executions = dict(stamp.get("executions", {})) if stamp else {}
    execution = profile.execution.settings()
    previous = executions.get(profile.execution.name)
    if previous is not None:  # stamps before these settings existed, or held the name
        previous = {**PAPER_EXECUTION.settings(), **previous}
        previous.pop("name", None)
    if previous not in (None, execution) and (cache / profile.eval_stage).exists():
        raise SystemExit(
            f"{cache} holds episodes of execution {profile.execution.name!r} with other "
            f"settings ({previous}, now {execution}): delete {cache / profile.eval_stage} "
            "to rerun them, or name the execution anew"
        )
    executions[profile.execution.name] = execution
    cache.mkdir(parents=True, exist_ok=True)
    stamped = {"settings": settings, "methods": methods, "executions": executions}
    path.write_text(json.dumps(stamped, indent=2, sort_keys=True) + "\n")


def _settings_of(stamp: dict) -> dict:
    # A stamp's cache settings, without those that are not (written before they were
    # left out) and without settings added since at their default.
    return _without_added_defaults(
        {k: v for k, v in stamp["settings"].items() if k not in SHARED_CACHE_FIELDS}
    )


def _without_added_defaults(settings: dict) -> dict:
    # A setting added after caches were stamped, left out at its default, so that a stamp
    # written before it existed and one written since compare equal.
    return {k: v for k, v in settings.items() if ADDED_SETTINGS.get(k, object()) != v}


def _method_settings(fields: dict, methods: tuple[str, ...]) -> dict[str, object]:
    # method -> its own settings (JSON values), from a profile's fields as a dict
    return {
        m: _jsonable({key: fields.get(name, {}).get(m) for name, key in PER_METHOD_FIELDS.items()})
        for m in methods
    }


def _read_stamp(path: Path, methods: tuple[str, ...]) -> dict | None:
    # {"settings", "methods"}, or None without a stamp. A stamp of the earlier flat layout
    # (every setting at the top, per-method dicts, methods not listed) reads as naming the
    # settings of `methods` and of every method its dicts mention, so that a partial run's
    # restamp keeps the other methods' settings.
    if not path.is_file():
        return None
    stamp = json.loads(path.read_text())
    if "settings" in stamp:
        return stamp
    flat = {k: v for k, v in stamp.items() if k not in PER_METHOD_FIELDS}
    named = dict.fromkeys((*methods, *(m for f in PER_METHOD_FIELDS for m in stamp[f])))
    return {"settings": flat, "methods": _method_settings(stamp, tuple(named))}


def _jsonable(value: object) -> object:
    return json.loads(json.dumps(value))


def stage_seconds(profile: Profile, cache: Path) -> tuple[float, list[str]]:
    # (seconds the ledger holds for this profile's stages, finished stages it has no entry for)
    ledger = read_json(cache / STAGE_SECONDS_FILE)
    finished = list(_finished_stages(profile, cache))
    return sum(v for k, v in ledger.items() if _ours(profile, k)), [
        k for k in finished if k not in ledger
    ]


def _ours(profile: Profile, stage: str) -> bool:
    # Whether a ledger entry (collect/TASK, validation/TASK, train|eval/METHOD/UNIT or
    # fit/METHOD/TASK) belongs to this profile's tasks and methods: a partial run of a
    # shared per-task cache counts its own stages, not its neighbours', and a profile its
    # own execution's evaluations and its own training seed's stages, not another's
    # (eval_<execution>/METHOD/UNIT, train_seed<S>/METHOD/UNIT).
    kind, *rest = stage.split("/")
    if kind in ("collect", "validation"):
        return rest[0] in profile.tasks
    if kind not in (profile.train_stage, profile.eval_stage, profile.fit_stage):
        return False
    method, unit = rest
    return method in profile.methods and unit in (*profile.unit_names(), *profile.tasks)


def _finished_stages(profile: Profile, cache: Path) -> dict[str, Path]:
    # stage name (as in the ledger) -> its done-marker, for this profile's finished stages
    paths = {f"collect/{t}": cache / "data" / t for t in profile.tasks}
    paths |= {f"validation/{t}": cache / "validation" / t for t in profile.tasks}
    paths |= {
        f"{stage}/{m}/{u}": cache / stage / m / u
        for m in profile.methods
        for u in profile.unit_names()
        for stage in (profile.train_stage, profile.eval_stage)
    }
    return {stage: _marker(path) for stage, path in paths.items() if done(path)}


def stage_commits(profile: Profile, cache: Path) -> dict[str, str]:
    # The commit every finished stage (fit results included) was produced at; several when
    # a stage was resumed across commits (from the ledger), NOT_RECORDED for old markers.
    ledger = read_json(cache / STAGE_COMMITS_FILE)
    commits = {}
    for stage, marker in _finished_stages(profile, cache).items():
        recorded = ledger.get(stage) or [_marker_commit(marker) or NOT_RECORDED]
        commits[stage] = ", ".join(recorded)
    for method in profile.methods:
        for task in profile.tasks:
            fit = read_json(cache / profile.fit_stage / method / f"{task}.json")
            if fit:
                commits[f"{profile.fit_stage}/{method}/{task}"] = fit.get("commit", NOT_RECORDED)
    return commits


def check_clean(profile: Profile, cache: Path) -> None:
    # --require-clean: this code is committed, and every finished stage came from it.
    commit = provenance.git_commit()
    if commit.endswith("-dirty") or commit == "unknown":
        raise SystemExit(
            f"--require-clean: the code is at {commit!r}; commit your changes (or drop the flag)"
        )
    others = {s: c for s, c in stage_commits(profile, cache).items() if c != commit}
    if others:
        listed = "; ".join(f"{s}: {c}" for s, c in sorted(others.items()))
        raise SystemExit(
            f"--require-clean: {cache} holds stages from other code than {commit} ({listed}); "
            "delete them (their folder and .done marker, or fit/*.json), pass another "
            "--cache-dir, or drop the flag to mix them (the report then lists the commits)"
        )


def read_json(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def write_json(path: Path, data: dict) -> None:
    # Atomic: a kill mid-write leaves the previous file, never a torn one.
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def update_json(path: Path, change: Callable[[dict], None]) -> None:
    """Read `path`, `change` the dict in place and write it back, under an exclusive lock:
    two benchmark processes over disjoint methods may share a cache (and the costs file)
    without losing each other's ledger entries."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(f".{path.name}.lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        data = read_json(path)
        change(data)
        write_json(path, data)


@dataclasses.dataclass
class StageTime:
    """What `stage_clock` measured of this invocation (set when the block exits)."""

    seconds: float = 0.0


@contextmanager
def stage_clock(cache: Path, stage: str) -> Iterator[StageTime]:
    # Adds the stage's seconds to the ledger even when it is interrupted, so a stage resumed
    # over several invocations is counted in full and the summary's wall time spans them all.
    # The yielded StageTime holds this invocation's seconds alone (for the cost model).
    clock, started = StageTime(), time.perf_counter()
    try:
        yield clock
    finally:
        seconds, commit = time.perf_counter() - started, provenance.git_commit()
        clock.seconds = seconds

        def add_seconds(ledger: dict) -> None:
            ledger[stage] = round(ledger.get(stage, 0.0) + seconds, 1)

        def add_commit(commits: dict) -> None:
            if commit not in commits.setdefault(stage, []):
                commits[stage].append(commit)

        update_json(cache / STAGE_SECONDS_FILE, add_seconds)
        update_json(cache / STAGE_COMMITS_FILE, add_commit)


def _marker(path: Path) -> Path:
    return path.with_name(path.name + ".done")


def done(path: Path) -> bool:
    return _marker(path).is_file()


def mark_done(path: Path) -> None:
    # JSON with the commit the stage finished at; markers written before held a bare time.
    finished = {"finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "commit": provenance.git_commit()}
    write_json(_marker(path), finished)


def _marker_commit(marker: Path) -> str | None:
    try:
        return json.loads(marker.read_text()).get("commit")
    except (json.JSONDecodeError, AttributeError):  # an old marker: a timestamp line
        return None
