"""`phoenix log decode|summary|plot IMAGE`: SD-card images (whole card or log region).

The image is decoded by host_tools/logfmt.py with the firmware's own format (firmware/card.py,
firmware/drivers/sdlog.py); every defect is reported with its block and the records it costs.
A damaged image exits EXIT_LOG_DAMAGED (4): without --lenient nothing is written, with it the
intact records are used (each record once).

decode   --csv: one row per record, columns = schema field names (firmware units, in the names:
         mdeg, mnm, us ...); --npz: one numpy array per field plus t_s and the defect lists.
summary  steps (swings begun: first step + every single stance, as fsm.GaitFSM.steps counts),
         states visited, hip tracking error (RMS of measured - commanded per leg, active states
         and all), faults, tick-time percentiles, lost records.
plot     seed Figure 6.1 (commanded vs measured hip per leg, states shaded, faults marked),
         Figures 6.3 / 6.4 (per-step hip / knee overlays on normalised step time), the FSM
         timeline with knee clutch states; PNG files, matplotlib Agg backend.
"""
import sys

from host_tools.errors import EXIT_LOG_DAMAGED, LogDamaged, UsageError, progress

TICK_BUDGET_US = 1000   # one 1 kHz tick (docs/architecture.md)
STEP_STARTS = ("first_step", "single_stance")


def _fsm():
    from firmware.control import fsm
    return fsm


# --- loading ----------------------------------------------------------------------------------

def read_image(path, first_block=None, region="auto"):
    """-> (records structured numpy array, logfmt.LogReport).  The image is a whole card or the
    log region (region "auto" tells them apart, logfmt.looks_like_card; a given first_block
    means the log region).  No intact block -> UsageError."""
    from host_tools import logfmt
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise UsageError("cannot read %s: %s" % (path, e.strerror or e))
    if len(data) < 512:
        raise UsageError("%s: %d bytes, not a log image (512-byte blocks)" % (path, len(data)))
    if len(data) > 8 << 20:
        progress("decoding %s (%.1f MB) ..." % (path, len(data) / 1e6))
    if first_block is not None:
        region = "log"
    records, rep = logfmt.decode_card(data, region or "auto", first_block)
    if not records:
        raise UsageError("%s: no intact log block found (%s)" % (path, rep.summary()))
    return logfmt.to_numpy(records), rep


def report_lines(path, rep):
    """What the decoder found, one line each: the card's regions, every defect (block, kind,
    records affected), notes, the firmware's own loss count."""
    from firmware import card as CARD
    lines = []
    if rep.region == "card":
        lines.append("%s: whole card image; the log region starts at block %d "
                     "(docs/card-layout.md)" % (path, CARD.LOG_FIRST_BLOCK))
        lines.extend("%s: %s" % (path, c) for c in rep.card)
    for d in rep.defects[:200]:
        lines.append("%s: %s" % (path, d.line()))
    if len(rep.defects) > 200:
        lines.append("%s: ... %d defects in all" % (path, len(rep.defects)))
    lines.extend("%s: note: %s" % (path, n) for n in rep.notes)
    if rep.lost:
        lines.append("%s: the firmware counted %d record(s) it could not log" % (path, rep.lost))
    return lines


def damage_verdict(path, rep):
    n, exact = rep.records_lost_to_damage()
    from host_tools.logfmt import lost_text
    return ("%s: the log is damaged: %d defect(s), %s lost to the damage"
            % (path, len(rep.defects), lost_text(n, exact)))


def load(args):
    """read_image, the report on stderr, and the verdict: a damaged image stops here (exit 4)
    unless --lenient.  -> (arr, rep)"""
    arr, rep = read_image(args.image, args.first_block, args.region)
    for line in report_lines(args.image, rep):
        progress(line)
    if rep.damaged() and not args.lenient:
        raise LogDamaged(damage_verdict(args.image, rep) + "; nothing written (--lenient "
                         "decodes the intact records)")
    return arr, rep


def exit_status(path, rep):
    """--lenient on a damaged image: the output is written, the status still says damaged."""
    if rep.damaged():
        progress(damage_verdict(path, rep) + "; the intact records were used (--lenient)")
        return EXIT_LOG_DAMAGED
    return 0


def boot_mask(arr):
    """Records logged before the drives were enabled.  Until then the loop keeps the buses
    cycling but does not step the FSM (firmware/control/loop.py, "Boot"): state seated,
    time_ms 0, both hip references 0.  The leading such records of each session (the tick
    counter restarts at a boot) are these."""
    import numpy as np
    fsm = _fsm()
    n = len(arr)
    pre = ((np.asarray(arr["time_ms"]) == 0) & (np.asarray(arr["hip_ref_l_mdeg"]) == 0)
           & (np.asarray(arr["hip_ref_r_mdeg"]) == 0) & (np.asarray(arr["state"]) == fsm.SEATED))
    tick = np.asarray(arr["tick"], dtype=np.int64)
    starts = np.concatenate(([0], np.flatnonzero(np.diff(tick) <= 0) + 1, [n]))
    mask = np.zeros(n, dtype=bool)
    for a, b in zip(starts[:-1], starts[1:]):
        not_pre = np.flatnonzero(~pre[a:b])
        end = a + (int(not_pre[0]) if len(not_pre) else b - a)
        mask[a:end] = True
    return mask


def param_stretches(arr, rep):
    """[(start, end_exclusive, param_seq, ParamDump or None)]: the runs of the records'
    param_seq field, each with the set's dump from the card (logfmt, KIND_PARAMS blocks).
    param_seq restarts at every boot (the boot set is 0), so a stretch takes the dump with its
    param_seq nearest on the card to its first record (a dump is written next to the switch)."""
    import numpy as np
    tick = np.asarray(arr["tick"], dtype=np.int64)
    session = np.concatenate(([0], np.cumsum(np.diff(tick) <= 0)))   # a boot restarts tick
    out = []
    for a, b, key in segments(session * 65536 + np.asarray(arr["param_seq"], dtype=np.int64)):
        s = key & 0xFFFF
        near = None
        if a < len(rep.record_blocks):
            at = rep.record_blocks[a]
            cands = [d for d in rep.dumps if d.seq == s]
            if cands:
                near = min(cands, key=lambda d: abs(d.block - at))
        out.append((a, b, s, near))
    return out


def _changes(old, new, limit=8):
    from host_tools import paramfile as PF
    diffs = ["%s %s -> %s" % (PF.name_of(pid), PF.value_text(pid, old[pid]),
                              PF.value_text(pid, new[pid]))
             for pid in range(min(len(old), len(new))) if old[pid] != new[pid]]
    if len(diffs) > limit:
        diffs = diffs[:limit] + ["+%d more" % (len(diffs) - limit)]
    return diffs


def param_lines(arr, rep, t):
    out = []
    prev = None
    for a, b, seq, dump in param_stretches(arr, rep):
        where = "t %.3f-%.3f s (ticks %d..%d, %d records)" % (
            t[a], t[b - 1], int(arr["tick"][a]), int(arr["tick"][b - 1]), b - a)
        if dump is None:
            out.append("parameters %s: param_seq %d; no parameter dump on the card for this set"
                       % (where, seq))
        else:
            line = "parameters %s: param_seq %d, table CRC 0x%08x (dump in block %d%s)" % (
                where, seq, dump.crc, dump.block, "" if dump.crc_ok else ", CRC does not match")
            if prev is not None:
                ch = _changes(prev.values, dump.values)
                line += "; changed: " + (", ".join(ch) if ch else "nothing")
            out.append(line)
        prev = dump if dump is not None else prev
    return out


def timebase(tick):
    """Seconds since the first record, continuous across sessions (the tick counter restarts at
    each boot): each record advances by its tick difference when that is a plausible forward
    step (lost records), else by one tick."""
    import numpy as np
    t = np.asarray(tick, dtype=np.int64)
    d = np.diff(t)
    d = np.where((d > 0) & (d < 60000), d, 1)
    return np.concatenate(([0], np.cumsum(d))) / 1000.0


def segments(state):
    """Runs of equal state: [(start, end_exclusive, state)]."""
    import numpy as np
    s = np.asarray(state)
    if len(s) == 0:
        return []
    edges = np.flatnonzero(np.diff(s)) + 1
    starts = np.concatenate(([0], edges))
    ends = np.concatenate((edges, [len(s)]))
    return [(int(a), int(b), int(s[a])) for a, b in zip(starts, ends)]


def steps(arr):
    """Step windows: a swing (first step or single stance) and the double stance that follows
    it.  [(start, heel_strike or None, end_exclusive, swing_leg)]; heel strike = entry into
    double stance (seed Sec. 4.6)."""
    fsm = _fsm()
    starts = {fsm.STATE_NAMES.index(n) for n in STEP_STARTS}
    ds = fsm.STATE_NAMES.index("double_stance")
    segs = segments(arr["state"])
    out = []
    for i, (a, b, s) in enumerate(segs):
        if s not in starts:
            continue
        heel = None
        end = b
        if i + 1 < len(segs) and segs[i + 1][2] == ds:
            heel = segs[i + 1][0]
            end = segs[i + 1][1]
        out.append((a, heel, end, int(arr["swing"][a]) & 1))
    return out


def fault_onsets(arr):
    """Indices where the fault bits go from 0 to non-zero, or the FSM enters FAULT."""
    import numpy as np
    fsm = _fsm()
    f = np.asarray(arr["faults"]) != 0
    on = np.flatnonzero(f & ~np.concatenate(([False], f[:-1])))
    st = np.asarray(arr["state"]) == fsm.FAULT
    enter = np.flatnonzero(st & ~np.concatenate(([False], st[:-1])))
    return sorted(set(on.tolist()) | set(enter.tolist()))


def summarize(arr, rep):
    """Everything `log summary` prints, as a dict (numbers in deg / s / us).  The records before
    the drives were enabled (boot_mask) are counted apart: they are not in the states, steps or
    tracking figures (their references are 0 while the hips rest at the seated angle)."""
    import numpy as np
    fsm = _fsm()
    n = len(arr)
    t_all = timebase(arr["tick"])
    boot = boot_mask(arr)
    live = arr[~boot]
    t = t_all[~boot]
    segs = segments(live["state"])
    visited = {}
    for a, b, s in segs:
        name = fsm.STATE_NAMES[s] if 0 <= s < len(fsm.STATE_NAMES) else "state%d" % s
        v = visited.setdefault(name, {"entries": 0, "records": 0})
        v["entries"] += 1
        v["records"] += b - a
    st = steps(live) if len(live) else []
    is_active = np.array([bool(fsm.is_active(s)) for s in range(fsm.N_STATES)] +
                         [False] * (256 - fsm.N_STATES), dtype=bool)
    active = is_active[np.asarray(live["state"], dtype=np.int64) & 0xFF]
    track = {}
    for leg in ("l", "r"):
        err = (np.asarray(live["hip_%s_mdeg" % leg], dtype=np.float64)
               - np.asarray(live["hip_ref_%s_mdeg" % leg], dtype=np.float64)) / 1000.0
        track[leg] = {
            "rms_all": float(np.sqrt(np.mean(err ** 2))) if len(err) else None,
            "rms_active": float(np.sqrt(np.mean(err[active] ** 2))) if active.any() else None,
            "max_abs": float(np.max(np.abs(err))) if len(err) else None,
        }
    faults = np.asarray(arr["faults"], dtype=np.int64)
    bits = {}
    for bit in range(32):
        hit = np.flatnonzero((faults >> bit) & 1)
        if len(hit):
            bits[bit] = {"records": int(len(hit)), "first_tick": int(arr["tick"][hit[0]]),
                         "first_t": float(t_all[hit[0]])}
    tick_us = np.asarray(arr["tick_us"], dtype=np.float64)
    pct = {p: float(np.percentile(tick_us, p)) for p in (50, 90, 99, 99.9)}
    lost_dmg, exact = rep.records_lost_to_damage()
    return {
        "records": n,
        "duration_s": float(t_all[-1]) + 0.001,
        "sessions": len(rep.sessions),
        "lost": rep.lost,
        "boot": {"records": int(boot.sum()), "sessions": int(len(np.flatnonzero(
            boot & ~np.concatenate(([False], boot[:-1])))))},
        "steps": len(st),
        "step_times_s": [float(t[e - 1] - t[a]) + 0.001 for a, _h, e, _l in st],
        "visited": visited,
        "tracking": track,
        "fault_bits": bits,
        "fault_onsets": len(fault_onsets(arr)),
        "fault_entries": visited.get("fault", {}).get("entries", 0),
        "tick_us": {"pct": pct, "max": float(tick_us.max()),
                    "over_budget": int(np.count_nonzero(tick_us > TICK_BUDGET_US))},
        "params": param_lines(arr, rep, t_all),
        "defects": {"bad_blocks": list(rep.bad), "seq_gaps": list(rep.seq_gaps),
                    "torn_final": rep.torn_final, "count": len(rep.defects),
                    "records_lost": lost_dmg, "exact": exact,
                    "lines": [d.line() for d in rep.defects]},
    }


# --- decode -----------------------------------------------------------------------------------

def cmd_decode(args):
    if not args.csv and not args.npz:
        raise UsageError("log decode: give --csv OUT and/or --npz OUT")
    import numpy as np
    arr, rep = load(args)
    names = arr.dtype.names
    if args.csv:
        try:
            with open(args.csv, "w", encoding="ascii", newline="") as f:
                f.write(",".join(names) + "\n")
                cols = [arr[n].tolist() for n in names]
                step = 100000
                for i in range(0, len(arr), step):
                    rows = zip(*[c[i:i + step] for c in cols])
                    f.write("".join(",".join(map(str, r)) + "\n" for r in rows))
                    if len(arr) > step:
                        progress("  %d/%d rows" % (min(i + step, len(arr)), len(arr)))
        except OSError as e:
            raise UsageError("cannot write %s: %s" % (args.csv, e.strerror or e))
        progress("wrote %d records x %d columns to %s" % (len(arr), len(names), args.csv))
    if args.npz:
        gaps = np.array(rep.seq_gaps, dtype=np.int64).reshape(-1, 3)
        dumps = sorted(rep.params.values(), key=lambda d: d.block)
        extra = {
            "t_s": timebase(arr["tick"]),
            "boot": boot_mask(arr),
            "bad_blocks": np.array(rep.bad, dtype=np.int64),
            "seq_gaps": gaps,
            "torn_final": np.int64(-1 if rep.torn_final is None else rep.torn_final),
            "lost": np.int64(rep.lost),
            "defects": np.array([d.line() for d in rep.defects], dtype=str),
            "param_dump_seq": np.array([d.seq for d in dumps], dtype=np.int64),
            "param_dump_values": (np.array([d.values for d in dumps], dtype=np.int64)
                                  if dumps else np.zeros((0, 0), dtype=np.int64)),
        }
        try:
            np.savez_compressed(args.npz, **extra, **{n: arr[n] for n in names})
        except OSError as e:
            raise UsageError("cannot write %s: %s" % (args.npz, e.strerror or e))
        progress("wrote %d records (%d arrays) to %s" % (len(arr), len(names) + len(extra),
                                                         args.npz))
    print(rep.summary())
    return exit_status(args.image, rep)


# --- summary ----------------------------------------------------------------------------------

def format_summary(path, s):
    out = ["%s: %d records, %.3f s, %d session(s), %d record(s) lost by the firmware"
           % (path, s["records"], s["duration_s"], s["sessions"], s["lost"])]
    bt = s["boot"]
    out.append("boot: %d record(s) (%.3f s) before the drives were enabled (state seated, "
               "time 0, references 0; %d session(s)): not counted in the steps, states or "
               "tracking below" % (bt["records"], bt["records"] / 1000.0, bt["sessions"]))
    if s["steps"]:
        times = s["step_times_s"]
        out.append("steps: %d (step time mean %.3f s, min %.3f, max %.3f)"
                   % (s["steps"], sum(times) / len(times), min(times), max(times)))
    else:
        out.append("steps: 0")
    out.append("states visited: " + ", ".join(
        "%s %.3f s (%d entr%s)" % (k, v["records"] / 1000.0, v["entries"],
                                  "y" if v["entries"] == 1 else "ies")
        for k, v in s["visited"].items()))
    tr = s["tracking"]

    def rms(leg, key):
        v = tr[leg][key]
        return "-" if v is None else "%.3f" % v
    out.append("hip tracking error RMS (measured - commanded): active states L %s R %s deg; "
               "all states L %s R %s deg; max |error| L %s R %s deg"
               % (rms("l", "rms_active"), rms("r", "rms_active"), rms("l", "rms_all"),
                  rms("r", "rms_all"), rms("l", "max_abs"), rms("r", "max_abs")))
    if s["fault_bits"]:
        out.append("faults: %d onset(s), FAULT state entered %d time(s); bits: %s"
                   % (s["fault_onsets"], s["fault_entries"], ", ".join(
                       "bit %d (0x%x) in %d records, first at tick %d (t=%.3f s)"
                       % (b, 1 << b, v["records"], v["first_tick"], v["first_t"])
                       for b, v in s["fault_bits"].items())))
    else:
        out.append("faults: none (FAULT state entered %d time(s))" % s["fault_entries"])
    tu = s["tick_us"]
    out.append("tick time: p50 %.0f us, p90 %.0f, p99 %.0f, p99.9 %.0f, max %.0f; %d tick(s) "
               "over the %d us budget" % (tu["pct"][50], tu["pct"][90], tu["pct"][99],
                                          tu["pct"][99.9], tu["max"], tu["over_budget"],
                                          TICK_BUDGET_US))
    out.extend(s["params"])
    d = s["defects"]
    from host_tools.logfmt import lost_text
    out.append("image defects: %d bad block(s), %d sequence gap(s), torn final block: %s; "
               "%d defect(s) in all, %s lost to damage"
               % (len(d["bad_blocks"]), len(d["seq_gaps"]),
                  "none" if d["torn_final"] is None else d["torn_final"], d["count"],
                  lost_text(d["records_lost"], d["exact"])))
    out.extend("  " + line for line in d["lines"][:20])
    if len(d["lines"]) > 20:
        out.append("  ... %d defects in all" % len(d["lines"]))
    return out


def cmd_summary(args):
    arr, rep = load(args)
    for line in format_summary(args.image, summarize(arr, rep)):
        print(line)
    return exit_status(args.image, rep)


# --- plot -------------------------------------------------------------------------------------

def _state_colors():
    import matplotlib
    fsm = _fsm()
    cmap = matplotlib.colormaps["tab20"]
    return {s: cmap(s % 20) for s in range(fsm.N_STATES)}


def _shade(ax, t, segs, colors, seen):
    fsm = _fsm()
    for a, b, s in segs:
        label = None
        if s not in seen:
            seen.add(s)
            label = fsm.STATE_NAMES[s] if 0 <= s < fsm.N_STATES else "state%d" % s
        t1 = t[b] if b < len(t) else t[-1] + 0.001
        ax.axvspan(t[a], t1, color=colors.get(s, "grey"), alpha=0.25, lw=0, label=label)


def _mark_params(ax, t, switches, arr):
    # a vertical line where the running parameter set changes (the records' param_seq)
    for k, i in enumerate(switches):
        ax.axvline(t[i], color="tab:brown", lw=1.2, ls=":",
                   label="parameter set switch" if k == 0 else None)
        ax.annotate("param_seq %d" % int(arr["param_seq"][i]), (t[i], 1.0),
                    xycoords=("data", "axes fraction"), fontsize=7, rotation=90,
                    ha="right", va="top", color="tab:brown")


def param_switches(arr):
    """Indices of the records where param_seq differs from the record before."""
    return [a for a, _b, _s in segments(arr["param_seq"])[1:]]


def _mark_faults(ax, t, onsets):
    for k, i in enumerate(onsets):
        ax.axvline(t[i], color="red", lw=1.2, ls="-", label="fault" if k == 0 else None)


def plot_tracking(arr, t, path):
    import matplotlib.pyplot as plt
    segs = segments(arr["state"])
    colors = _state_colors()
    onsets = fault_onsets(arr)
    import numpy as np
    boot = boot_mask(arr)
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(12, 6.5))
    seen = set()
    for ax, leg, name in zip(axes, ("l", "r"), ("left", "right")):
        _shade(ax, t, segs, colors, seen)
        for k, (a, b, on) in enumerate(x for x in segments(boot) if x[2]):
            ax.axvspan(t[a], t[b - 1] + 0.001, color="grey", alpha=0.35, lw=0,
                       label="boot: drives not enabled, no reference" if k == 0 else None)
        ref = np.asarray(arr["hip_ref_%s_mdeg" % leg], dtype=np.float64) / 1000.0
        ref[boot] = np.nan             # the boot records' 0 is not a commanded angle
        ax.plot(t, ref, "--", lw=1.2, color="tab:green", label="commanded")
        ax.plot(t, arr["hip_%s_mdeg" % leg] / 1000.0, lw=1.0, color="tab:purple",
                label="measured")
        _mark_faults(ax, t, onsets)
        _mark_params(ax, t, param_switches(arr), arr)
        ax.set_ylabel("%s hip angle [deg]\n(+ flexion)" % name)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title("Hip trajectory tracking (cf. seed Figure 6.1)")
    handles, labels = [], []
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="center right", fontsize=8)
    fig.tight_layout(rect=(0, 0, 0.84, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_step_overlays(arr, st, path, joint):
    """joint 'hip' (Figure 6.3) or 'knee' (Figure 6.4): swing-leg and stance-leg angle of every
    step against percent of the step time, the mean, and the mean heel strike."""
    import numpy as np
    import matplotlib.pyplot as plt
    grid = np.linspace(0.0, 100.0, 201)
    fig, axes = plt.subplots(1, 2, sharey=True, figsize=(11, 4.5))
    heels = []
    for ax, role in zip(axes, ("swing", "stance")):
        curves = []
        refs = []
        for a, heel, e, swing_leg in st:
            leg = swing_leg if role == "swing" else 1 - swing_leg
            y = arr["%s_%s_mdeg" % (joint, "lr"[leg])][a:e] / 1000.0
            if len(y) < 2:
                continue
            x = np.linspace(0.0, 100.0, len(y))
            curves.append(np.interp(grid, x, y))
            if joint == "hip":
                refs.append(np.interp(grid, x, arr["hip_ref_%s_mdeg" % "lr"[leg]][a:e] / 1000.0))
            ax.plot(x, y, color="tab:blue" if role == "swing" else "tab:orange", alpha=0.3, lw=0.8)
            if role == "swing" and heel is not None:
                heels.append(100.0 * (heel - a) / max(1, e - 1 - a))
        if curves:
            ax.plot(grid, np.mean(curves, axis=0), color="black", lw=1.8, label="mean measured")
        if refs:
            ax.plot(grid, np.mean(refs, axis=0), color="tab:green", ls="--", lw=1.4,
                    label="mean commanded")
        if heels:
            ax.axvline(np.mean(heels), color="grey", ls="--", lw=1, label="heel strike (mean)")
        ax.set_title("%s %s (%d steps)" % (role, joint, len(curves)))
        ax.set_xlabel("percent of step time (swing start = 0)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("%s angle [deg] (+ flexion)" % joint)
    fig.suptitle("Per-step %s angles (cf. seed Figure %s)" % (joint, "6.3" if joint == "hip"
                                                              else "6.4"))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_fsm(arr, t, path):
    import matplotlib.pyplot as plt
    fsm = _fsm()
    onsets = fault_onsets(arr)
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(12, 6),
                             gridspec_kw={"height_ratios": [3, 1]})
    axes[0].step(t, arr["state"], where="post", color="tab:blue", lw=1.2)
    axes[0].set_yticks(range(fsm.N_STATES))
    axes[0].set_yticklabels(fsm.STATE_NAMES, fontsize=8)
    axes[0].set_title("FSM timeline")
    _mark_faults(axes[0], t, onsets)
    _mark_params(axes[0], t, param_switches(arr), arr)
    axes[0].grid(alpha=0.3)
    axes[1].step(t, arr["knee_lock_l"], where="post", label="left knee")
    axes[1].step(t, arr["knee_lock_r"], where="post", label="right knee", ls="--")
    axes[1].set_yticks(range(5))
    axes[1].set_yticklabels(("unlocked", "locking", "locked", "unlocking", "fault"), fontsize=7)
    _mark_faults(axes[1], t, onsets)
    axes[1].legend(fontsize=8, loc="upper right")
    axes[1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_all(arr, out_dir, start=None, end=None, log=progress):
    """Write the plots into out_dir; returns the paths written."""
    import pathlib
    import matplotlib
    matplotlib.use("Agg")
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = timebase(arr["tick"])
    if start is not None or end is not None:
        keep = (t >= (start if start is not None else -1)) & (t <= (end if end is not None
                                                                    else t[-1] + 1))
        if not keep.any():
            raise UsageError("no records between --start and --end")
        arr = arr[keep]
        t = t[keep]
    written = []
    p = out / "tracking.png"
    plot_tracking(arr, t, p)
    written.append(p)
    log("wrote %s" % p)
    st = steps(arr)
    if st:
        for joint in ("hip", "knee"):
            p = out / ("steps_%s.png" % joint)
            plot_step_overlays(arr, st, p, joint)
            written.append(p)
            log("wrote %s" % p)
    else:
        log("no steps in the log: step overlays not drawn")
    p = out / "fsm.png"
    plot_fsm(arr, t, p)
    written.append(p)
    log("wrote %s" % p)
    return written


def cmd_plot(args):
    arr, rep = load(args)
    written = plot_all(arr, args.out, args.start, args.end)
    for p in written:
        print(p)
    return exit_status(args.image, rep)


# --- argparse ---------------------------------------------------------------------------------

def register(sub):
    p = sub.add_parser("log", help="decode, summarise and plot SD-card log images",
                       description="SD-card images written by firmware/drivers/sdlog.py: the "
                                   "whole card (`dd if=/dev/sdX of=card.img`, or the bench's "
                                   "out/sd.img) or its log region (docs/card-layout.md).  Every "
                                   "defect is listed with its block and the records it costs; a "
                                   "damaged image exits 4 without output unless --lenient.")
    ls = p.add_subparsers(dest="log_command", required=True, metavar="ACTION")

    def image_args(q):
        q.add_argument("image", metavar="IMAGE",
                       help="raw image: the whole card (as the bench writes out/sd.img) or its "
                            "log region")
        q.add_argument("--region", choices=("auto", "card", "log"), default="auto",
                       help="what IMAGE holds (default auto: a whole card if no log block "
                            "precedes the log region's start, docs/card-layout.md)")
        q.add_argument("--first-block", type=int, default=None, metavar="N",
                       help="IMAGE is the log region and starts at card block N (for the "
                            "report)")
        q.add_argument("--lenient", action="store_true",
                       help="decode what is intact even if the image is damaged (the exit "
                            "status is still 4)")

    d = ls.add_parser("decode", help="records to CSV and/or NPZ",
                      description="Decode every intact record, each once; report truncation, "
                                  "torn, bad, zeroed, missing and duplicated blocks on stderr.")
    image_args(d)
    d.add_argument("--csv", metavar="OUT", help="CSV, one row per record")
    d.add_argument("--npz", metavar="OUT", help="numpy .npz, one array per field")
    d.set_defaults(func=cmd_decode)

    s = ls.add_parser("summary", help="steps, states, tracking error, faults, tick times",
                      description="Print the boot records, steps, states visited, hip tracking "
                                  "error (RMS), faults, tick-time percentiles, which parameter "
                                  "set ran when, and the image's defects.")
    image_args(s)
    s.set_defaults(func=cmd_summary)

    q = ls.add_parser("plot", help="tracking, per-step overlays, FSM timeline (PNG)",
                      description="Write tracking.png (seed Fig. 6.1), steps_hip.png / "
                                  "steps_knee.png (Figs. 6.3 / 6.4) and fsm.png into DIR.")
    image_args(q)
    q.add_argument("--out", required=True, metavar="DIR", help="output directory")
    q.add_argument("--start", type=float, metavar="S", help="first second to plot")
    q.add_argument("--end", type=float, metavar="S", help="last second to plot")
    q.set_defaults(func=cmd_plot)


if __name__ == "__main__":  # python -m host_tools.log_cmd is not the entry point
    sys.exit("use: python -m host_tools log ...")
