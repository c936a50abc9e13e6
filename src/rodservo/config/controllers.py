"""The arms' controllers as a whole config names them: every address resolved (bounded in time)
and no two arms on one controller (the spelling of each address: `rodservo.config.addresses`)."""
from __future__ import annotations

from rodservo.config.addresses import resolve
from rodservo.config.schema import Config
from rodservo.errors import ConfigError


def check_arm_addresses(cfg: Config, timeout_s: float | None = None) -> dict[str, set[str]]:
    """For a driver that connects to `robot.arms[].host`: resolve every arm's address (bounded by
    `timeout_s`, default ``robot.<driver>.resolve_timeout_s``) and refuse (ConfigError, one line
    naming the arm and the host) a name that does not resolve, and two arms sharing an address.
    Returns {arm name: addresses}; {} for drivers that do not talk to a network."""
    block = cfg.robot.blocks.get(cfg.robot.driver)
    if not getattr(type(block), "connects_to_hosts", False):
        return {}
    if timeout_s is None:
        timeout_s = float(getattr(block, "resolve_timeout_s", 2.0))
    out: dict[str, set[str]] = {}
    for i, arm in enumerate(cfg.robot.arms):
        where = f"robot.arms[{i}].host (arm '{arm.name}')"
        try:
            out[arm.name] = resolve(arm.host, timeout_s)
        except TimeoutError:
            raise ConfigError(f"{where}: {arm.host!r} did not resolve within {timeout_s:g} s "
                              f"(no name server answering?); give the controller's IP address") from None
        except (OSError, UnicodeError) as exc:
            reason = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
            raise ConfigError(f"{where}: {arm.host!r} does not resolve ({reason}); "
                              f"give the controller's IP address or a known host name") from None
    names = list(out)
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            shared = out[names[a]] & out[names[b]]
            if shared:
                raise ConfigError(f"robot.arms: arms '{names[a]}' and '{names[b]}' both name the controller "
                                  f"{sorted(shared)[0]} (hosts {cfg.robot.arms[a].host!r}, "
                                  f"{cfg.robot.arms[b].host!r}); each arm needs its own")
    return out
