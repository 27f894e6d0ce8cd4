"""Process settings every entry point needs before torch is imported (import this module first),
and ``one_line`` for the one-line message a refused command exits with.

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
