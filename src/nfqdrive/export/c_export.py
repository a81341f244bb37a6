"""C export: a header and a source (float32, static const weights, <math.h> only) + host test."""

from __future__ import annotations

import math
import shutil
import subprocess
import textwrap
from importlib import resources
from pathlib import Path
from string import Template

import numpy as np

from nfqdrive.control.nfq_controller import NFQController
from nfqdrive.export.network import FoldedPolicy, fingerprint, fold

#: Flags the generated code is tested with (and must stay warning-free under).
STRICT_CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-O2")
#: Extra warnings for microcontrollers: no silent double arithmetic (software-emulated on
#: most float-only FPUs), no implicit narrowing. The policy source passes these too.
MCU_CFLAGS = ("-pedantic", "-Wdouble-promotion", "-Wconversion", "-Wshadow")


def _template(name: str) -> Template:
    text = resources.files("nfqdrive.export").joinpath("templates", name).read_text(
        encoding="utf-8")
    return Template(text)


def c_float(value: float) -> str:
    """A float32 C literal that parses back to exactly ``np.float32(value)``."""
    v = np.float32(value)
    if not np.isfinite(v):
        raise ValueError(f"cannot write a non-finite weight ({value}) into C source")
    # Shortest digits that round-trip in float32; scientific form always has '.' and an
    # exponent, so the 'f' suffix is valid C for every value (including -0.).
    return np.format_float_scientific(v, unique=True) + "f"


def _array(values: np.ndarray, indent: str = "    ", per_line: int = 5) -> str:
    flat = [c_float(v) for v in np.asarray(values).reshape(-1)]
    lines = [", ".join(flat[i:i + per_line]) for i in range(0, len(flat), per_line)]
    return (",\n" + indent).join(lines)


def _matrix(name: str, m: np.ndarray, comment: str) -> str:
    rows = ",\n".join("    {" + _array(row, indent="     ") + "}" for row in m)
    n, k = m.shape
    return f"/* {comment} */\nstatic const float {name}[{n}][{k}] = {{\n{rows}\n}};"


def _vector(name: str, v: np.ndarray, comment: str) -> str:
    return (f"/* {comment} */\nstatic const float {name}[{v.shape[0]}] = {{\n    "
            f"{_array(v)}\n}};")


# What each state column is, beside the task's names and units (SpeedTaskConfig.state_names,
# .state_units). Column 0 depends on the controller's load signal, and the C step forms it
# from different inputs: the current argument, or the speed and the struct's memory of the
# speed at the previous step, compressed beyond one band as task.compress_speed_change does.
# "{UNAME}" and "{band}" are filled in per controller.
_LOAD_MEANING = {
    "current": "measured armature current I (the current_a argument)",
    "speed_change": ("speed change since the last decision, compressed beyond one band: "
                     "band * asinhf((speed_rad_s - previous_speed) / band), band = "
                     "{UNAME}_BAND_RAD_S = {band} rad/s, previous_speed the struct's (the "
                     "change itself up to about one band per cycle, growing with its "
                     "logarithm beyond); 0 at the first step after reset"),
    "load_estimate": ("the load estimate less {UNAME}_LOAD_PRIOR: the current above what "
                      "holding the speed draws, per unit of speed change, over the steps "
                      "whose speed changes by at least 0.4 bands (band = {UNAME}_BAND_RAD_S "
                      "= {band} rad/s), kept in the struct; 0 at the first step after reset"),
}
_STATE_MEANING = (
    "integrated output U before this cycle's step (the struct's u)",
    "speed error E = target - speed",
    "measured wheel speed",
)
# NAME_step's line(s) forming state[0], per load signal (4 spaces: the function body).
_LOAD_INPUT = {
    "current": "    state[0] = current_a; /* A */",
    "speed_change": (
        "    /* rad/s per cycle since the last decision, compressed beyond one band as the\n"
        "     * Python controller's (band * asinh(change / band)), 0 at the first after reset;\n"
        "     * current_a is not an input of this controller (only checked to be finite above) */\n"
        "    state[0] = ctl->has_previous\n"
        "        ? {UNAME}_BAND_RAD_S\n"
        "          * asinhf((speed_rad_s - ctl->previous_speed) / {UNAME}_BAND_RAD_S)\n"
        "        : 0.0f;"),
    "load_estimate": (
        "    /* the load estimate after this reading (A per rad/s per cycle) less its prior, as\n"
        "     * the Python controller's: a step whose speed changes by at least 0.4 bands\n"
        "     * updates the least-squares sums (earlier steps keep 0.95 of their weight), a\n"
        "     * smaller change the current held in this direction of travel (0.9 kept) */\n"
        "    if (ctl->has_previous) {{\n"
        "        float change = speed_rad_s - ctl->previous_speed;\n"
        "        int side = speed_rad_s + ctl->previous_speed < 0.0f ? 1 : 0;\n"
        "        float held = ctl->held_current[side];\n"
        "        if (fabsf(change) >= 0.4f * {UNAME}_BAND_RAD_S) {{\n"
        "            ctl->current_change = 0.95f * ctl->current_change\n"
        "                                  + (current_a - held) * change;\n"
        "            ctl->change_square = 0.95f * ctl->change_square + change * change;\n"
        "        }} else {{\n"
        "            ctl->held_current[side] = 0.9f * held + 0.1f * current_a;\n"
        "        }}\n"
        "    }}\n"
        "    state[0] = ctl->current_change / ctl->change_square - {UNAME}_LOAD_PRIOR;"),
}
# The header's note on NAME_step, per load signal.
_STEP_NOTE = {
    "current": " * This controller's state[0] is current_a.",
    "speed_change": (
        " * This controller's state[0] is the speed change since the previous decision\n"
        " * (ctl->previous_speed; reset clears it, so the first step after reset sees 0),\n"
        " * compressed beyond one band: band * asinhf(change / band), band =\n"
        " * {UNAME}_BAND_RAD_S. It is not the current: current_a only has to be finite."),
    "load_estimate": (
        " * This controller's state[0] is the load estimate less {UNAME}_LOAD_PRIOR, from\n"
        " * current_a and the speed change since the previous decision (the struct keeps its\n"
        " * sums; reset returns them to the prior, so the first step after reset sees 0)."),
}
# The maths functions the firmware part calls, per load signal (the header's first lines).
_MATH_FUNCTIONS = {
    "current": "expf, isfinite",
    "speed_change": "expf, asinhf, isfinite",
    "load_estimate": "expf, fabsf, isfinite",
}


def _state_layout(policy: FoldedPolicy, uname: str) -> str:
    """The header's state-layout lines, "[i] name [unit]: meaning", wrapped to 90 columns."""
    load = _LOAD_MEANING[policy.load_signal].format(UNAME=uname,
                                                    band=f"{policy.task_config.band:g}")
    meanings = (load, *_STATE_MEANING)
    lines = []
    for i, (nm, un, what) in enumerate(zip(policy.state_names, policy.state_units, meanings,
                                           strict=True)):
        lines += textwrap.wrap(f"[{i}] {nm} [{un}]: {what}", width=90,
                               initial_indent=" *   ", subsequent_indent=" *       ")
    return "\n".join(lines)


def diagonal_blocks(w: np.ndarray) -> int:
    """The most equal blocks on the diagonal of ``w`` (out, in) outside which every weight is
    exactly 0 -- the layout :meth:`QFunction.average <nfqdrive.nfq.QFunction.average>` gives
    an averaged controller's later layers -- or 1."""
    n_out, n_in = w.shape
    rows, cols = np.indices(w.shape)
    for k in range(math.gcd(n_out, n_in), 1, -1):
        if n_out % k or n_in % k:
            continue
        if not np.any(w[rows // (n_out // k) != cols // (n_in // k)]):
            return k
    return 1


def _blocks(name: str, w: np.ndarray, k: int, comment: str) -> str:
    n_out, n_in = w.shape[0] // k, w.shape[1] // k
    blocks = [w[m * n_out:(m + 1) * n_out, m * n_in:(m + 1) * n_in] for m in range(k)]
    text = ",\n".join("    {\n" + ",\n".join("     {" + _array(row, indent="      ") + "}"
                                                for row in block) + "\n    }"
                       for block in blocks)
    return (f"/* {comment} */\nstatic const float {name}[{k}][{n_out}][{n_in}] = {{\n{text}\n}};")


_TANH_DEF = """
/* tanh from one expf: exact at the limits (expf overflow gives 1 - 0, underflow -1) and
 * within a few float32 ulps elsewhere, so only expf is needed from the maths library. */
static float nfq_tanh(float x)
{
    return 1.0f - 2.0f / (1.0f + expf(2.0f * x));
}
"""


def generate_c(policy: FoldedPolicy, name: str = "nfq_policy",
               version: str = "") -> dict[str, str]:
    """Source text of ``NAME.h``, ``NAME.c`` and ``NAME_host_test.c`` for a folded policy."""
    uname = name.upper()
    sizes = policy.layer_sizes
    h0 = sizes[0]
    weights = [
        _matrix("w_state", policy.w_state.astype(np.float32),
                f"first layer on the state ({', '.join(policy.state_names)}), folded with the "
                "input scaling"),
        _matrix("bias_per_action", policy.bias_per_action.astype(np.float32),
                "first layer bias for each action: the dU input folded in"),
    ]
    decls: list[str] = []
    body: list[str] = []
    block_index = ""  # the block loop's variable, declared only where a layer has blocks
    ind = " " * 8
    if policy.rest:
        decls.append(f"    float h0[{h0}];")
        body += [f"{ind}for (j = 0; j < {h0}; ++j) {{",
                 f"{ind}    h0[j] = nfq_tanh(base[j] + bias_per_action[a][j]);",
                 f"{ind}}}"]
    else:
        body.append(f"{ind}z = base[0] + bias_per_action[a][0];")
    for i, (w, b) in enumerate(policy.rest, start=1):
        last = i == len(policy.rest)
        n_out, n_in = w.shape
        if last:
            weights.append(_vector("w_out", w[0].astype(np.float32), "output unit weights"))
            weights.append(f"static const float b_out = {c_float(b[0])};")
            body += [f"{ind}z = b_out;",
                     f"{ind}for (k = 0; k < {n_in}; ++k) {{",
                     f"{ind}    z += w_out[k] * h{i - 1}[k];",
                     f"{ind}}}"]
        else:
            blocks = diagonal_blocks(w)
            rows, cols = n_out // blocks, n_in // blocks
            if blocks > 1:  # an averaged controller: each member's block, not the zeros between
                weights.append(_blocks(f"w{i}", w.astype(np.float32), blocks,
                                       f"hidden layer {i} weights: {blocks} blocks on the "
                                       "diagonal, one per averaged network (0 between them)"))
                loop, t, wij = [f"{ind}for (m = 0; m < {blocks}; ++m) {{"], ind + "    ", "[m]"
                row0, col0 = f"m * {rows} + ", f"m * {cols} + "
                block_index = ", m"
            else:
                weights.append(_matrix(f"w{i}", w.astype(np.float32),
                                       f"hidden layer {i} weights"))
                loop, t, wij, row0, col0 = [], ind, "", "", ""
            weights.append(_vector(f"b{i}", b.astype(np.float32), f"hidden layer {i} bias"))
            decls.append(f"    float h{i}[{n_out}];")
            body += [*loop,
                     f"{t}for (j = 0; j < {rows}; ++j) {{",
                     f"{t}    float s = b{i}[{row0}j];",
                     f"{t}    for (k = 0; k < {cols}; ++k) {{",
                     f"{t}        s += w{i}{wij}[j][k] * h{i - 1}[{col0}k];",
                     f"{t}    }}",
                     f"{t}    h{i}[{row0}j] = nfq_tanh(s);",
                     f"{t}}}",
                     *([f"{ind}}}"] if loop else [])]
    ts = c_float(policy.target_scale)
    if policy.output == "sigmoid":
        q_expr = f"(1.0f / (1.0f + expf(-z))) / {ts}"
    else:
        q_expr = f"z / {ts}"
    layout = _state_layout(policy, uname)
    band = policy.task_config.band
    acts = ", ".join(f"[{i}] {v:+g}" for i, v in enumerate(policy.action_values))
    summary = "-".join(map(str, [4, *sizes])) + " (state inputs, tanh hidden units, " + (
        f"{policy.output} output)")
    subs = {
        "name": name, "UNAME": uname, "version": version, "n_actions": policy.n_actions,
        "u_min": f"{policy.u_min:g}", "u_max": f"{policy.u_max:g}",
        "u_min_c": c_float(policy.u_min), "u_max_c": c_float(policy.u_max),
        "state_layout": layout, "action_list": acts, "layer_summary": summary,
        "fingerprint": fingerprint(policy),
        "action_values": ", ".join(c_float(v) for v in policy.action_values),
        "weights": "\n\n".join(weights), "h0": h0, "declarations": "\n".join(decls),
        "body": "\n".join(body), "q_expr": q_expr,
        "block_index": block_index,
        "tanh_def": _TANH_DEF if policy.rest else "",
        "load_signal": policy.load_signal,
        "speed_change": int(policy.load_signal == "speed_change"),
        "load_estimate": int(policy.load_signal == "load_estimate"),
        "load_prior_c": c_float(policy.task_config.prior),
        "band": f"{band:g}", "band_c": c_float(band),
        "math_functions": _MATH_FUNCTIONS[policy.load_signal],
        "load_input": _LOAD_INPUT[policy.load_signal].format(UNAME=uname),
        "step_note": _STEP_NOTE[policy.load_signal].format(UNAME=uname),
        "state_line": " ".join(policy.state_names),
    }
    return {
        f"{name}.h": _template("policy.h.in").substitute(subs),
        f"{name}.c": _template("policy.c.in").substitute(subs),
        f"{name}_host_test.c": _template("host_test.c.in").substitute(subs),
    }


def export_c(controller: NFQController, out_dir: Path, name: str = "nfq_policy") -> list[Path]:
    """Write ``NAME.h``, ``NAME.c`` (the firmware part) and ``NAME_host_test.c`` to OUT_DIR.

    The firmware part needs only <math.h>, uses float32 and no dynamic memory; see the
    generated header for units, the state layout and the ``NAME_step`` call. Returns the
    paths written.
    """
    from nfqdrive import __version__

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for fname, text in generate_c(fold(controller), name, __version__).items():
        path = out_dir / fname
        tmp = path.with_name(f".{fname}.tmp")
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(path)
        paths.append(path)
    return paths


def build_host_test(out_dir: Path, name: str = "nfq_policy", *, cc: str = "gcc",
                    cflags: tuple[str, ...] = STRICT_CFLAGS) -> Path:
    """Compile ``NAME.c`` + ``NAME_host_test.c`` in OUT_DIR into ``OUT_DIR/NAME_host_test``.

    Raises RuntimeError with the compiler's output if compilation fails (or warns: the
    default flags include -Werror).
    """
    if shutil.which(cc) is None:
        raise RuntimeError(f"C compiler {cc!r} not found")
    out_dir = Path(out_dir)
    exe = out_dir / f"{name}_host_test"
    cmd = [cc, *cflags, f"{name}.c", f"{name}_host_test.c", "-lm", "-o", exe.name]
    proc = subprocess.run(cmd, cwd=out_dir, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stdout}{proc.stderr}")
    return exe
