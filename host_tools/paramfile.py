"""TOML parameter files: read, check against the firmware's own table, write with comments.

A parameter file is flat TOML, one key per parameter, named exactly as in firmware/params.py
TABLE, the unit being part of the name (docs/parameters.md):

    # therapist settings for pilot A
    max_hip_flexion_deg = 30
    step_time_s = 1.2

Values are in the unit of the name (deg, s, %, m, kg, ms, N*m/deg, N*m*s/deg), ints or floats.
There is no second copy of the table here: names, units, scales, ranges, the cross-parameter
rules and their reason codes all come from firmware.params (by_name, from_value, validate).

A file may hold a subset of the keys.  What the missing keys take is the caller's choice and is
always stated: `params validate` fills them with the table defaults, `params push` with the
device's current values (pulled first), see docs/host_tools.md.
"""
import difflib
import math
import tomllib

import tomli_w

from firmware import params as P

from host_tools.errors import UsageError

# The unit suffix a name carries for each unit string of the table.  Only used to recognise a key
# that names a real parameter with another unit (max_hip_flexion_rad); a unit the map does not
# know falls back to the name's last "_" token.
_UNIT_SUFFIX = {"deg": "deg", "s": "s", "%": "pct", "m": "m", "kg": "kg", "ms": "ms",
                "N*m/deg": "nm_per_deg", "N*m*s/deg": "nms_per_deg"}


def row(pid):
    return P.TABLE[pid]


def name_of(pid):
    return P.TABLE[pid][1]


def unit_of(pid):
    return P.TABLE[pid][2]


def stem_of(pid):
    """The name without its unit suffix: max_hip_flexion_deg -> max_hip_flexion."""
    name, unit = P.TABLE[pid][1], P.TABLE[pid][2]
    suffix = _UNIT_SUFFIX.get(unit)
    if suffix and name.endswith("_" + suffix):
        return name[:-len(suffix) - 1]
    return name.rsplit("_", 1)[0]


def value_of(pid, stored):
    """Stored int -> the number written in a file: an int when exact, else the shortest float
    that converts back to the same stored int (14290 mdeg -> 14.29)."""
    scale = P.TABLE[pid][3]
    if stored % scale == 0:
        return stored // scale
    return P.to_value(pid, stored)


def value_text(pid, stored):
    return repr(value_of(pid, stored))


def allowed_text(pid):
    """'20..40' or '0 (derive) or 0.323..0.508' in the row's unit."""
    r = P.TABLE[pid]
    span = "%s..%s" % (value_text(pid, r[4]), value_text(pid, r[5]))
    if pid in P.DERIVED_IF_ZERO:
        return "0 (derive) or " + span
    return span


def describe(pid):
    """One comment line for a written file: unit, range, default, meaning."""
    r = P.TABLE[pid]
    return "[%s] allowed %s, default %s. %s" % (r[2], allowed_text(pid), value_text(pid, r[6]),
                                                r[7])


# --- reading ------------------------------------------------------------------------------------

def _type_name(v):
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, list):
        return "an array"
    if isinstance(v, dict):
        return "a table"
    return "a " + v.__class__.__name__  # dates and times


def _shown(key):
    """A key as it can be shown on one line (TOML quoted keys may hold any character)."""
    return key if key.isprintable() else key.encode("unicode_escape").decode("ascii")


def _unknown_key_problem(key):
    key = _shown(key)
    # A real parameter's stem with another (or no) unit suffix: say which unit the table uses.
    best = -1
    for pid in range(P.N_PARAMS):
        stem = stem_of(pid)
        if key == stem or key.startswith(stem + "_"):
            if best < 0 or len(stem) > len(stem_of(best)):
                best = pid
    if best >= 0:
        stem = stem_of(best)
        if key == stem:
            return "%s: missing unit: %s uses %s (write %s)" % (key, stem, unit_of(best),
                                                                 name_of(best))
        return "%s: wrong unit: %s uses %s (write %s)" % (key, stem, unit_of(best), name_of(best))
    close = difflib.get_close_matches(key, [r[1] for r in P.TABLE], n=1, cutoff=0.8)
    if close:
        return "unknown key '%s' (did you mean %s?)" % (key, close[0])
    return "unknown key '%s'" % key


def parse_doc(doc):
    """A parsed TOML document -> (given, problems).

    given: {pid: stored int} for every key that is a known parameter with a usable number.
    problems: one line per key that is unknown, has the wrong unit, the wrong type, is not finite
    or is finer than the table's resolution.  Ranges are not judged here (check() does it with
    the firmware's validate on a complete set)."""
    given = {}
    problems = []
    for key, v in doc.items():
        pid = P.by_name(key)
        if pid < 0:
            problems.append(_unknown_key_problem(key))
            continue
        unit = unit_of(pid)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            problems.append("%s: wrong type: expected a number in %s, got %s"
                            % (key, unit, _type_name(v)))
            continue
        scale = row(pid)[3]
        if isinstance(v, float) and not math.isfinite(v * scale):
            problems.append("%s = %r: not a finite number" % (key, v))
            continue
        stored = P.from_value(pid, v)
        # from_value rounds; a value the device cannot hold exactly is refused rather than
        # silently changed (what is pushed must be what the file says).
        if abs(v * scale - stored) > 1e-6 * max(1.0, abs(v * scale)):
            problems.append("%s = %r: finer than the resolution %s %s"
                            % (key, v, repr(1 / scale) if scale > 1 else "1", unit))
            continue
        given[pid] = stored
    return given, problems


def loads(text, source="<string>"):
    """TOML text -> (given, problems); a TOML syntax error raises UsageError."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise UsageError("%s: not valid TOML: %s" % (source, e))
    return parse_doc(doc)


def load(path):
    """Read a parameter file -> (given, problems).  Unreadable / not TOML -> UsageError."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise UsageError("cannot read %s: %s" % (path, e.strerror or e))
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise UsageError("%s: not a text (UTF-8) file" % path)
    return loads(text, str(path))


def complete(given, base):
    """A full value list: base (N_PARAMS stored ints) with the given pids replaced."""
    values = [int(v) for v in base]
    if len(values) != P.N_PARAMS:
        raise UsageError("base parameter set has %d values, the table %d"
                         % (len(values), P.N_PARAMS))
    for pid, v in given.items():
        values[pid] = v
    return values


def check(values, given=None, base_label="default"):
    """Judge a complete set with the firmware's own validate(); one line per problem.

    given: pids that came from the file (others are labelled "(<base_label>, not in file)")."""
    errs = P.validate(list(values))
    if not errs:
        return []
    inconsistent = [pid for pid, reason in errs if reason == P.R_INCONSISTENT]
    problems = []
    for pid, reason in errs:
        if pid < 0:
            problems.append("parameter set: %s" % P.REASON_NAMES[reason])
            continue
        name = name_of(pid)
        shown = "%s = %s" % (name, value_text(pid, values[pid]))
        if given is not None and pid not in given:
            shown += " (%s, not in file)" % base_label
        unit = unit_of(pid)
        r = row(pid)
        if reason == P.R_BELOW_MIN:
            problems.append("%s: below minimum %s %s (allowed %s)"
                            % (shown, value_text(pid, r[4]), unit, allowed_text(pid)))
        elif reason == P.R_ABOVE_MAX:
            problems.append("%s: above maximum %s %s (allowed %s)"
                            % (shown, value_text(pid, r[5]), unit, allowed_text(pid)))
        elif reason == P.R_INCONSISTENT:
            others = [name_of(p) for p in inconsistent if p != pid]
            why = rule_text(pid, values, inconsistent)
            problems.append("%s: inconsistent with %s: %s" % (
                shown, ", ".join(others) or "other values",
                why or "cross-parameter rule, see docs/parameters.md"))
        else:
            problems.append("%s: %s" % (shown, P.REASON_NAMES[reason]))
    return problems


_SEGMENTS = {P.P_THIGH_LENGTH_M: P.THIGH_PER_MILLE, P.P_SHANK_LENGTH_M: P.SHANK_PER_MILLE,
             P.P_FOOT_LENGTH_M: P.FOOT_PER_MILLE}


def rule_text(pid, values, inconsistent):
    """Why `pid` breaks a cross-parameter rule of firmware/params.py _cross_checks, in words with
    the numbers (the firmware reports only "inconsistent"; docs/parameters.md lists the rules)."""
    v = [value_of(p, values[p]) for p in range(P.N_PARAMS)]
    step = (P.P_STEP_TIME_S, P.P_DOUBLE_STANCE_PCT, P.P_KNEE_LOCK_LEAD_MS)
    if pid in step and all(p in inconsistent for p in step):
        ds_ms = v[P.P_STEP_TIME_S] * v[P.P_DOUBLE_STANCE_PCT] * 10
        return ("double stance lasts step_time_s x double_stance_pct = %.0f ms, shorter than "
                "knee_lock_lead_ms = %.0f ms: the front knee could not be locked again before "
                "single stance loads it (seed Sec. 4.6, 4.8)" % (ds_ms, v[P.P_KNEE_LOCK_LEAD_MS]))
    knee = (P.P_KNEE_LOCK_TIMEOUT_MS, P.P_KNEE_LOCK_LEAD_MS, P.P_KNEE_UNLOCK_LEAD_MS)
    if pid in knee and all(p in inconsistent for p in knee):
        return ("knee_lock_timeout_ms = %.0f ms must exceed both knee_lock_lead_ms (%.0f ms) and "
                "knee_unlock_lead_ms (%.0f ms), or every scheduled clutch change would be "
                "reported as a knee fault" % (v[P.P_KNEE_LOCK_TIMEOUT_MS],
                                              v[P.P_KNEE_LOCK_LEAD_MS], v[P.P_KNEE_UNLOCK_LEAD_MS]))
    # rule 3: a length derived from the height (stored 0) outside the brace range; the height's
    # line explains every such length, a length's line only itself
    derived_bad = [p for p in _SEGMENTS if p in inconsistent and values[p] == 0]
    if pid == P.P_PILOT_HEIGHT_M:
        segs = derived_bad
    else:
        segs = [pid] if pid in derived_bad else []
    texts = []
    for seg in segs:
        r = row(seg)
        derived = v[P.P_PILOT_HEIGHT_M] * _SEGMENTS[seg] / 1000.0
        texts.append("%s derived from pilot_height_m = %s m (Appendix A: %.3f x height = %.3f m) "
                     "is outside the brace range %s..%s m (seed Sec. 2.3): enter the measured "
                     "%s" % (name_of(seg), value_text(P.P_PILOT_HEIGHT_M,
                                                      values[P.P_PILOT_HEIGHT_M]),
                             _SEGMENTS[seg] / 1000.0, derived, value_text(seg, r[4]),
                             value_text(seg, r[5]), name_of(seg)))
    return "; ".join(texts)


def check_file(path, base=None, base_label="default"):
    """Read and judge a file; every problem is listed (file-level ones first, then the
    firmware's range and cross-parameter verdicts on the keys that could be read).  Missing keys
    take `base` (default: the table defaults).  Returns (values, given, problems)."""
    given, problems = load(path)
    values = complete(given, P.defaults() if base is None else base)
    return values, given, problems + check(values, given, base_label)


# --- writing ------------------------------------------------------------------------------------

def dumps(values, pids=None, header=()):
    """TOML text of `values` (stored ints, N_PARAMS long): each key preceded by a comment line
    with its unit, allowed range, default and meaning.  pids: which keys (default all)."""
    lines = ["# " + h for h in header]
    if header:
        lines.append("")
    for pid in (range(P.N_PARAMS) if pids is None else pids):
        lines.append("# " + describe(pid))
        lines.append(tomli_w.dumps({name_of(pid): value_of(pid, values[pid])}).rstrip("\n"))
        lines.append("")
    return "\n".join(lines)


def write(path, text):
    try:
        with open(path, "w", encoding="utf-8") as f:
            f.write(text)
    except OSError as e:
        raise UsageError("cannot write %s: %s" % (path, e.strerror or e))
