"""Process settings every entry point needs before torch is imported (import this module first),
``one_line`` for the one-line message a refused command exits with, and ``parse_cli``: ``tyro.cli``
whose refusals (a value outside a flag's choices, a value of the wrong type, an unknown or missing
flag) are that one line too, instead of tyro's multi-line box.

- ``OMP_WAIT_POLICY=PASSIVE``: on a shared 2-core machine OpenMP's default spin-waiting made
  2-thread matches and SAC updates 20-100x slower whenever another process used a core.
- ``HF_HUB_OFFLINE=1``: datasets are local; a missing file fails at once instead of trying the hub.
- Readable output: the terminal shows our stage headers, one progress bar per long loop and the
  summary. Unless ``--verbose`` is on the command line, third-party chatter is kept out:
  SVT-AV1's ``Svt[info]`` banner per encoded episode (``SVT_LOG``, read by the C library),
  FFmpeg's own info lines (``[mp4 @ ...]``, its level set through PyAV),
  Hugging Face ``datasets``' per-episode ``Map`` bars, Python warnings raised outside this
  project, and third-party log records below ERROR (lerobot's video-backend notice, ManiSkill's
  render-device fallback). Errors always show.
"""

import logging
import os
import sys
import warnings
from pathlib import Path

import tyro
from tyro import _errors as tyro_errors  # tyro's parse-error hook; tyro is pinned in requirements/lock.txt

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

VERBOSE = "--verbose" in sys.argv[1:]
"""``--verbose`` anywhere on the command line lets third-party output through."""

THIRD_PARTY_LOGGERS = ("lerobot", "mani_skill ", "datasets", "huggingface_hub", "torchcodec", "libav", "sapien")
"""Raised to ERROR. ManiSkill's logger really is named ``"mani_skill "`` (trailing space) and
resets its own level on import, so it also gets a filter, which survives that."""


def one_line(error: BaseException | str) -> str:
    """The message of ``error`` on one line, for a script's exit: its lines joined, each ended by
    '; ' unless it already ends in ':', ';' or '.'."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return " ".join(line if line[-1] in ":;." or i == len(lines) - 1 else line + ";" for i, line in enumerate(lines))


def _flag(argument) -> str:
    return "/".join(argument.lowered.name_or_flags) or str(argument.lowered.metavar)


REPO = Path(__file__).resolve().parents[1]


def _one_line_refusal(script_file: str):
    """A tyro parse-error hook that raises ``SystemExit`` with one line, named after ``script_file``,
    for the parse errors users make; other errors keep tyro's box."""
    script = Path(script_file).resolve()
    name, help_hint = script.stem, f"(see python {script.relative_to(REPO)} --help)"

    def refuse(event: "tyro_errors.ParseErrorEvent") -> None:
        if isinstance(event, tyro_errors.InvalidChoice):
            raise SystemExit(f"{name}: {_flag(event.argument)} {event.value!r}: choose from {', '.join(event.choices)}")
        if isinstance(event, tyro_errors.InstantiationFailure) and event.argument is not None:
            raise SystemExit(f"{name}: {_flag(event.argument)}: {one_line(event.message)} {help_hint}")
        if isinstance(event, tyro_errors.UnrecognizedArgs):
            raise SystemExit(f"{name}: unrecognised argument(s) {' '.join(event.tokens)} {help_hint}")
        if isinstance(event, tyro_errors.MissingArgs):
            names = ", ".join(_flag(missing.arg) for missing in event.missing_arguments)
            raise SystemExit(f"{name}: missing required argument(s) {names} {help_hint}")

    return refuse


def parse_cli(cls, script_file: str, args: list[str] | None = None, **kwargs):
    """``tyro.cli(cls, args=args, **kwargs)`` for the script at ``script_file`` (its ``__file__``),
    whose refusals are one line: ``<script>: <flag> <what is wrong>``."""
    with tyro_errors.on_parse_error(_one_line_refusal(script_file)):
        return tyro.cli(cls, args=args, **kwargs)


def _errors_only(record: logging.LogRecord) -> bool:
    return record.levelno >= logging.ERROR


def quiet_third_party() -> None:
    """Keep third-party warnings and info out of the terminal (see the module docstring)."""
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 log level: 1 = errors only
    os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")
    warnings.filterwarnings("ignore")
    warnings.filterwarnings("default", module=r"(pipeline|tasks)(\.|$)")
    for name in THIRD_PARTY_LOGGERS:
        logging.getLogger(name).setLevel(logging.ERROR)  # children (lerobot.utils...) inherit it
    logging.getLogger("mani_skill ").addFilter(_errors_only)
    import av.logging  # lerobot hands FFmpeg back its own terminal logger after each encode

    av.logging.set_libav_level(av.logging.ERROR)


if not VERBOSE:
    quiet_third_party()
