"""``edge config`` and ``edge users``: the configuration file and the broker's accounts."""

from __future__ import annotations

import sys

import click

from edge import config
from edge.cli.base import (
    EXIT_USAGE,
    cli,
    load_config,
)
from edge.errors import EdgeError


@cli.group("config")
def config_group() -> None:
    """Check, show or print the example configuration."""


@config_group.command("check")
@click.pass_context
def config_check(ctx: click.Context) -> None:
    """Validate the config file; exit 3 naming the bad key and value."""
    path = config.resolve_path(ctx.find_root().params.get("config_path"))
    try:
        config.load(path)
    except EdgeError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_USAGE)
    click.echo(f"{path or 'defaults (no config file)'}: ok")


@config_group.command("show")
@click.option("--changed", is_flag=True, help="Only keys that differ from the defaults.")
@click.pass_context
def config_show(ctx: click.Context, changed: bool) -> None:
    """Print the settings in force (file over defaults) as TOML."""
    click.echo(config.dumps(load_config(ctx), only_changed=changed), nl=False)


@config_group.command("example")
def config_example() -> None:
    """Print the example file: every key at its default, commented out."""
    click.echo(config.example(), nl=False)


@cli.group("users")
def users_group() -> None:
    """Manage broker accounts: sensors, the daemon, admins (the broker.users_file)."""


def _users_file(ctx: click.Context) -> str:
    """The users file in force (``broker.users_file``, or the state directory's when that path
    is not writable: ``edge.accounts.users_path``)."""
    from edge import accounts

    return str(accounts.users_path(load_config(ctx).broker))


@users_group.command("add")
@click.argument("name")
@click.option("--role", type=click.Choice(["sensor", "bridge", "daemon", "admin"]), required=True,
              help="sensor: publishes skeleton/raw/<sensor>; bridge: edge/bridges/<name>; "
                   "admin: edge tune (docs/security.md).")
@click.option("--sensor", default="", help="For role sensor: the <sensor> it may publish.")
@click.option("--password", default=None,
              help="The password (default: generate one and print it once).")
@click.pass_context
def users_add(ctx: click.Context, name: str, role: str, sensor: str, password: str | None
              ) -> None:
    """Add or replace an account (takes effect when the broker restarts), e.g. a camera:
    edge users add kinect1 --role sensor --sensor kinect1."""
    from edge import users

    path = _users_file(ctx)
    secret = password or users.new_password()
    try:
        users.add(path, name, role, sensor, secret)
    except (EdgeError, OSError) as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"{name}: {role}{' for ' + sensor if sensor else ''} in {path}")
    if password is None:
        click.echo(f"password: {secret}")
    click.echo("restart the broker (edge run, or systemctl restart edge.target) to use it")


@users_group.command("remove")
@click.argument("name")
@click.pass_context
def users_remove(ctx: click.Context, name: str) -> None:
    """Remove an account."""
    from edge import users

    path = _users_file(ctx)
    try:
        found = users.remove(path, name)
    except (EdgeError, OSError) as exc:
        raise click.ClickException(str(exc)) from None
    if not found:
        raise click.ClickException(f"no user {name!r} in {path}")
    click.echo(f"{name}: removed from {path}")


@users_group.command("list")
@click.pass_context
def users_list(ctx: click.Context) -> None:
    """List the accounts (never the passwords)."""
    from pathlib import Path

    from edge import users

    path = _users_file(ctx)
    if not Path(path).exists():
        click.echo(f"{path} does not exist yet: the broker's first start makes it (with an "
                   "admin account); until then nobody may publish")
        return
    try:
        found = users.load(path)
    except (EdgeError, OSError) as exc:
        raise click.ClickException(str(exc)) from None
    for u in found.values():
        click.echo(f"{u.name:<20} {u.role:<7} {u.sensor}")
