"""``mdnex models``: the installed model plugins, or one model's details."""

from __future__ import annotations

import json

import click

from mdnex.cli import main
from mdnex.cli.options import json_option
from mdnex.errors import MdnexError


@main.command("models")
@click.option("--info", "info_name", default=None, metavar="NAME", help="Details of one model (its info()).")
@click.option("--config", default=None, help="Configuration passed to the model's info() (e.g. paper, tiny).")
@json_option(help="Print JSON.")
def models_cmd(info_name, config, as_json):
    """List installed models with their one-line description."""
    from mdnex.plugin import installed_models, resolve_model_class

    if info_name is None:
        rows = []
        for name, target in installed_models().items():
            try:
                cls = resolve_model_class(name)
                rows.append({"name": name, "description": cls.description.strip(), "inputs": sorted(cls.inputs),
                             "target": target})
            except MdnexError as e:  # one broken plugin must not hide the others
                rows.append({"name": name, "description": f"(cannot load: {e.what})", "inputs": [], "target": target})
        if as_json:
            click.echo(json.dumps(rows, indent=2))
            return
        width = max(len(r["name"]) for r in rows)
        for r in rows:
            click.echo(f"{r['name']:<{width}}  {r['description']}")
        return
    cls = resolve_model_class(info_name)
    fn = getattr(cls, "info", None)
    if callable(fn):
        try:
            info = fn(config) if config is not None else fn()
        except TypeError:
            info = fn()
        except MdnexError:
            raise
        except Exception as e:
            raise MdnexError(info_name, f"info() failed: {type(e).__name__}: {e}") from None
    else:
        info = {"name": cls.name, "description": cls.description, "inputs": sorted(cls.inputs)}
    if as_json or not isinstance(info, dict):
        click.echo(json.dumps(info, indent=2, default=str))
    else:
        for k, v in info.items():
            click.echo(f"{k}: {json.dumps(v, default=str) if isinstance(v, (dict, list)) else v}")
