"""The command line of the recorder: ``lerobot-histat-record [options]`` (see the package docstring)."""

# No `from __future__ import annotations`: lerobot's parser.wrap reads the real RecordConfig type
# from record_cli's annotations.
import logging

import draccus
from lerobot.configs import parser

from lerobot_histat.cli.errors import explain_parsing_error
from lerobot_histat.datasets.recording.config import RecordConfig, TaskReport
from lerobot_histat.datasets.recording.dataset_root import DatasetMismatchError
from lerobot_histat.datasets.recording.recorder import record_dataset
from lerobot_histat.datasets.recording.task_recorder import ExpertFactory

logger = logging.getLogger(__name__)


def import_env_types() -> None:
    """Register our env types with draccus before the command line is parsed."""
    try:
        import lerobot_histat.envs  # noqa: F401
    except ImportError as e:
        raise SystemExit(
            f"error: lerobot-histat's env types (lerobot_histat.envs) do not import: {e}. The install is "
            "incomplete; reinstall it with `make setup` (or `pip install -c constraints.txt -e .`)."
        ) from e


def print_reports(cfg: RecordConfig, reports: list[TaskReport]) -> None:
    print(f"\nDataset {cfg.repo_id} at {cfg.root_path}:")
    print(f"{'task':<22} {'existing':>8} {'new':>5} {'attempts':>8} {'success rate':>12} {'frames/s':>9}")
    for r in reports:
        rate = f"{r.recorded / r.attempts:.0%}" if r.attempts else "-"
        fps = f"{r.frames / r.seconds:.1f}" if r.seconds > 0 and r.frames else "-"
        print(f"{r.task:<22} {r.existing:>8} {r.recorded:>5} {r.attempts:>8} {rate:>12} {fps:>9}")
    print(f"total episodes for these tasks: {sum(r.total for r in reports)}")


@parser.wrap()
def record_cli(cfg: RecordConfig, expert_factory: ExpertFactory | None = None) -> list[TaskReport]:
    reports = record_dataset(cfg, expert_factory=expert_factory)
    print_reports(cfg, reports)
    short = [r.task for r in reports if r.total < cfg.num_episodes]
    if short:
        raise SystemExit(f"fewer than {cfg.num_episodes} successful episodes for: {', '.join(short)}")
    return reports


def main(expert_factory: ExpertFactory | None = None) -> None:
    """Parse ``sys.argv`` and record. ``expert_factory`` replaces our scripted experts (tests do)."""
    import datasets

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    datasets.disable_progress_bars()  # one "Map" bar per saved episode would drown our own bar
    import_env_types()
    try:
        record_cli(expert_factory=expert_factory)
    except draccus.utils.ParsingError as e:
        raise SystemExit(explain_parsing_error(e)) from None
    except (DatasetMismatchError, ValueError) as e:  # bad input: the message names problem and fix
        logger.debug("bad input", exc_info=True)
        raise SystemExit(f"error: {e}") from None


if __name__ == "__main__":
    main()
