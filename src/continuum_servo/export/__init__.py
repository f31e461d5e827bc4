"""A run in the tools roboticists use: ROS 2 bags / MCAP (Foxglove) and Rerun.

- :mod:`~continuum_servo.export.source`: a recording or a trial folder as one
  :class:`~continuum_servo.export.source.RigLog` with absolute times;
- :mod:`~continuum_servo.export.rosbag`: a rosbag2 folder (MCAP storage) or one
  ``.mcap`` file of standard ROS 2 messages (extra ``ros``);
- :mod:`~continuum_servo.export.rerun_view`: the Rerun view of a run, live or from a
  log (extra ``viz``).

docs/integrations.md lists the topics, entities and units.
"""

from __future__ import annotations

from pathlib import Path

from continuum_servo.errors import InputError

__all__ = ["EXPORT_FORMATS", "check_new_output", "export_run"]

EXPORT_FORMATS = ("rosbag2", "mcap", "rerun")


def check_new_output(out: Path, suffix: str | None = None, field: str = "out") -> None:
    """Refuse an output that exists (nothing is overwritten) or has no folder to go in.

    Raises
    ------
    InputError
        Naming ``field``, the library field that holds ``out``.
    """
    if suffix is not None and out.suffix.lower() != suffix:
        raise InputError(f"'{out}' must end in {suffix}", field=field)
    if out.exists():
        raise InputError(f"'{out}' exists (nothing overwritten)", field=field)
    if not out.parent.is_dir():
        raise InputError(f"folder '{out.parent}' does not exist", field=field)


def export_run(
    directory: str | Path,
    fmt: str,
    out: str | Path,
    *,
    trial: str | None = None,
    start_time: str | None = None,
) -> dict[str, int]:
    """What ``continuum-servo export`` does: load the folder, write ``out`` in ``fmt``.

    Parameters
    ----------
    directory : str or Path
        A recording or a trial folder (:func:`~continuum_servo.export.source.load_rig_log`).
    fmt : {"rosbag2", "mcap", "rerun"}
    out : str or Path
        New bag folder, ``.mcap`` file or ``.rrd`` file; never overwritten.
    trial, start_time : str, optional
        As in :func:`~continuum_servo.export.source.load_rig_log`.

    Returns
    -------
    dict of str to int
        Messages (bags) or rows (Rerun) written per topic or entity.
    """
    if fmt not in EXPORT_FORMATS:
        raise InputError(
            f"expected one of {', '.join(EXPORT_FORMATS)}, got {fmt!r}", field="format"
        )
    target = Path(out)
    suffix = {"mcap": ".mcap", "rerun": ".rrd"}.get(fmt)
    check_new_output(target, suffix)  # before reading anything
    from continuum_servo.export.source import load_rig_log

    log = load_rig_log(directory, trial=trial, start_time=start_time)
    if fmt == "rerun":
        from continuum_servo.export.rerun_view import write_rrd

        return write_rrd(log, target)
    from continuum_servo.export.rosbag import write_bag

    return write_bag(log, target, single_file=fmt == "mcap")
