"""Options spelled the same in two ``mdnex`` commands are the same option, and commands record their
command line one way (:mod:`mdnex.cli.options`)."""

from __future__ import annotations

import click
from click.testing import CliRunner

from mdnex.cli import main
from mdnex.cli.options import command_line

SHARED = ("--workers", "--executor", "--address", "--seed", "--window-s", "--stride-s", "--quiet", "--force",
          "--rules", "--mode", "--batch-size", "--limit", "--jobs", "--min-test-episodes", "--frame-stride")
"""``--agents`` is not among them: ``mdnex reproduce --agents`` takes a comma-separated list of modes."""


def _commands(group: click.Group, ctx: click.Context, path: tuple[str, ...] = ()):
    for name in group.list_commands(ctx):
        cmd = group.get_command(ctx, name)
        if isinstance(cmd, click.Group):
            yield from _commands(cmd, ctx, path + (name,))
        else:
            yield " ".join(path + (name,)), cmd


def _kind(p: click.Parameter) -> tuple:
    t = p.type
    return (type(t).__name__, getattr(t, "choices", None), getattr(t, "min", None), getattr(t, "min_open", None),
            p.is_flag if isinstance(p, click.Option) else None, tuple(getattr(p, "opts", ())))


def test_shared_options_have_one_type():
    seen: dict[str, tuple[str, tuple]] = {}
    for where, cmd in _commands(main, click.Context(main)):
        for p in cmd.params:
            for opt in set(getattr(p, "opts", ())) & set(SHARED):
                first = seen.setdefault(opt, (where, _kind(p)))
                assert first[1] == _kind(p), f"{opt}: mdnex {where} differs from mdnex {first[0]}"
    assert {"--workers", "--executor", "--quiet", "--seed", "--window-s"} <= set(seen)


def test_command_line_is_the_invocation_shell_quoted():
    @main.command("echo-command-line", hidden=True)
    @click.argument("words", nargs=-1)
    def _echo(words) -> None:
        click.echo(command_line())

    try:
        res = CliRunner().invoke(main, ["echo-command-line", "a b", "c"])
    finally:
        main.commands.pop("echo-command-line")
    assert res.exit_code == 0 and res.output.strip() == "mdnex echo-command-line 'a b' c"
