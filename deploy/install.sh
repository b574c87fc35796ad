#!/usr/bin/env bash
# Installs the PhenoRig agent on a board as a systemd service:
#   sudo deploy/install.sh [--extras gpio,oak] [--prefix /opt/phenorig] [--config my_rig.toml]
# - a dedicated user `phenorig` in dialout/video/plugdev/gpio (the groups are created if missing);
# - a venv in PREFIX/venv with the agent and only the extras the rig's cameras need;
# - the rig config in /etc/phenorig/rig.toml (kept if it exists), storage under /var/lib/phenorig;
# - the unit (deploy/phenorig-agent.service) and udev rules (deploy/70-phenorig.rules), then enable + start.
# Re-running upgrades the agent in place and keeps the config, spool and journal.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
src="$(dirname "$here")"
prefix=/opt/phenorig
extras=""
config=""
while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) prefix="$2"; shift 2 ;;
    --extras) extras="$2"; shift 2 ;;
    --config) config="$2"; shift 2 ;;
    -h|--help) sed -n '2,9p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done
[ "$(id -u)" = 0 ] || { echo "install.sh: run as root (sudo)" >&2; exit 2; }
if [ -n "$config" ] && [ ! -f "$config" ]; then echo "install.sh: no config file $config" >&2; exit 2; fi

for g in dialout video plugdev gpio; do getent group "$g" >/dev/null || groupadd --system "$g"; done
id phenorig >/dev/null 2>&1 || useradd --system --home-dir /var/lib/phenorig --shell /usr/sbin/nologin \
  --groups dialout,video,plugdev,gpio phenorig

python3 -m venv "$prefix/venv"
"$prefix/venv/bin/python" -m pip install -q --upgrade pip
spec="$src"; [ -n "$extras" ] && spec="$src[$extras]"
"$prefix/venv/bin/python" -m pip install -q "$spec"
install -d -m 0755 "$prefix"
install -m 0644 "$src/README.md" "$prefix/README.md"

install -d -m 0755 /etc/phenorig
install -d -m 0750 -o phenorig -g phenorig /var/lib/phenorig
if [ ! -f /etc/phenorig/rig.toml ]; then
  if [ -n "$config" ]; then cp "$config" /etc/phenorig/rig.toml
  else "$prefix/venv/bin/python" -m agent init sim --out /etc/phenorig/rig.toml 2>/dev/null \
        || cp "$src/config/sim.toml" /etc/phenorig/rig.toml; fi
  # storage on the service's state directory, whatever the example said
  sed -i -e 's|^spool_dir *=.*|spool_dir = "/var/lib/phenorig/spool"|' \
         -e 's|^journal_dir *=.*|journal_dir = "/var/lib/phenorig/journal"|' /etc/phenorig/rig.toml
fi
"$prefix/venv/bin/python" -m agent check --config /etc/phenorig/rig.toml --no-probe

sed -e "s|@PYTHON@|$prefix/venv/bin/python|" -e "s|@CONFIG@|/etc/phenorig/rig.toml|" \
    -e "s|@PREFIX@|$prefix|" "$here/phenorig-agent.service" > /etc/systemd/system/phenorig-agent.service
install -m 0644 "$here/70-phenorig.rules" /etc/udev/rules.d/70-phenorig.rules
if [ -d /run/systemd/system ]; then
  udevadm control --reload-rules && udevadm trigger
  systemctl daemon-reload
  systemctl enable --now phenorig-agent.service
  echo "phenorig-agent enabled and started: journalctl -u phenorig-agent -f"
else
  echo "installed; systemd is not running here, start it with: systemctl enable --now phenorig-agent"
fi
