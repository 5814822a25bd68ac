"""Many inputs in one command (fuse, calibrate mag, info): ``--scheduler``/``--workers``, a progress bar of the
files done, each file's errors and notes as it finishes, a summary table (or ``--json``), exit 1 if any failed."""

from __future__ import annotations

import contextlib
import functools

import click


def scheduler_options(command):
    """``--scheduler tcp://HOST:PORT|local`` and ``--workers N`` (local cluster size)."""
    @functools.wraps(command)
    def checked(*args, scheduler, workers, **kwargs):
        if workers is not None and scheduler != "local":
            raise click.UsageError("--workers sets the size of --scheduler local")
        return command(*args, scheduler=scheduler, workers=workers, **kwargs)

    with_workers = click.option("--workers", type=click.IntRange(1), metavar="N",
                                help="--scheduler local: worker processes (default: CPU count).")(checked)
    return click.option("--scheduler", metavar="ADDRESS",
                        help="Run each input as a task on a Dask cluster: tcp://HOST:8786, or 'local' for a "
                             "LocalCluster on this machine (needs: pip install 'imutool[dask]').")(with_workers)


def run_batch(label, runner, total, *, scheduler=None, workers=None, jobs=1, as_json=False, columns=None,
              text=None):
    """``runner(client=, jobs=, on_done=)`` → FileResults; rendered as described in the module docstring.

    ``columns``: (title, function of a result → str) for the summary table on stderr; ``text``: function
    of a result → text printed on stdout for each file that worked (in input order), instead of a table."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from imutool.cli.common import console, print_json
    from imutool.errors import ImutoolError

    con = console()
    bar = (TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with _client(scheduler, workers) as client, \
            Progress(*bar, console=con, disable=not con.is_terminal, transient=True) as progress:
        task = progress.add_task(label, total=total)

        def done(result):
            _report(con, result)
            progress.advance(task)

        results = runner(client=client, jobs=1 if client is not None else jobs, on_done=done)
    failed = [result.source for result in results if not result.ok]
    if as_json:
        print_json({"inputs": len(results), "failed": len(failed), "results": [r.to_dict() for r in results]})
    elif text is not None:
        click.echo("\n".join(text(result) for result in results if result.ok), nl=False)
    elif columns:
        _table(con, results, columns)
    if failed:
        names = ", ".join(failed[:3]) + (" …" if len(failed) > 3 else "")
        raise ImutoolError(f"{len(failed)} of {len(results)} inputs failed ({names})")


def _client(scheduler, workers):
    if scheduler is None:
        return contextlib.nullcontext()
    from imutool.batch import dask_client
    return dask_client(scheduler, workers)


def _report(con, result):
    for line in [f"imutool: warning: {w}" for w in result.warnings] + \
                [f"note: {result.source}: {note}" for note in result.notes] + \
                ([f"imutool: error: {result.error}"] if result.error else []):
        con.print(line, markup=False, highlight=False, soft_wrap=True)


def _table(con, results, columns):
    from rich.table import Table

    table = Table(show_edge=False, box=None, pad_edge=False)
    for title in ["input", *(title for title, _ in columns), "s", "result"]:
        table.add_column(title)
    for result in results:
        cells = [value(result) if result.ok else "" for _, value in columns]
        table.add_row(result.source, *cells, f"{result.seconds:.2f}", "ok" if result.ok else "failed")
    con.print(table)
