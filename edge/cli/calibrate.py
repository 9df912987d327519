"""``edge calibrate``: show or reset the automatic calibration of several sensors."""

from __future__ import annotations

import json
from typing import Any

import click

from edge.cli.base import EXIT_UNREACHABLE, cli, client_config, mqtt_options
from edge.errors import EdgeError


def format_calibration(data: dict[str, Any]) -> str:
    """One line per sensor: state, residual, age, and where it stands in the reference space."""
    lines = [f"reference {data.get('reference') or '(none yet)'}, fused stream "
             f"{data.get('name', 'fused')}"]
    for name, c in (data.get("sensors") or {}).items():
        res, age = c.get("residual"), c.get("age")
        text = f"  {name}: {c.get('state')}"
        if res is not None and c.get("state") != "reference":
            text += f", residual {1e3 * float(res):.0f} mm"
        if age is not None:
            text += f", age {float(age):.0f} s"
        if c.get("translation") is not None and c.get("state") != "reference":
            x, y, z = c["translation"]
            text += f", at ({x:+.2f}, {y:+.2f}, {z:+.2f}) m"
        if c.get("frames") is not None:
            text += f", {c['frames']} co-observed frames"
        lines.append(text)
    if not data.get("sensors"):
        lines.append("  no sensor seen yet")
    return "\n".join(lines)


@cli.command()
@mqtt_options
@click.option("--show", "action", flag_value="show", default=True,
              help="Print each sensor's calibration (the default).")
@click.option("--reset", "action", flag_value="reset",
              help="Forget the calibration (of SENSOR, or of every sensor) and start again.")
@click.option("--json", "as_json", is_flag=True, help="Print the reply as JSON.")
@click.argument("sensor", required=False)
@click.pass_context
def calibrate(ctx: click.Context, mqtt_host: str | None, mqtt_port: int | None,
              user: str | None, password: str | None, action: str, as_json: bool,
              sensor: str | None) -> None:
    """Show (--show) or reset (--reset [SENSOR]) the automatic multi-sensor calibration."""
    from edge import ask

    cfg = client_config(ctx, mqtt_host, mqtt_port, user, password)
    try:
        reply = ask.request(cfg.mqtt, {"cmd": "calibration", "action": action,
                                       "sensor": sensor})
    except ask.UnreachableError as exc:
        click.echo(f"edge calibrate: {exc}", err=True)
        raise SystemExit(EXIT_UNREACHABLE) from None
    except EdgeError as exc:
        raise click.ClickException(str(exc)) from None
    if reply.get("status") != "ok":
        raise click.ClickException(f"refused: {reply.get('error')}")
    data = reply.get("data") or {}
    if as_json:
        click.echo(json.dumps(data, indent=1))
        return
    if action == "reset":
        click.echo("reset: " + (", ".join(data.get("reset") or []) or "nothing to reset"))
    click.echo(format_calibration(data))
