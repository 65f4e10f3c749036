#!/usr/bin/env bash
# Install towerwatch on a tower processor (Debian/Ubuntu with systemd), idempotently.
#
#   sudo deploy/install.sh [--source DIR | --wheel FILE] [--find-links DIR] [--start]
#
# What it does:
#   - system user and group `towerwatch` (no login shell, home /var/lib/towerwatch);
#   - a virtualenv under /opt/towerwatch/venv with towerwatch installed from this checkout
#     (or a wheel; --find-links DIR installs offline from a folder of wheels);
#   - /etc/towerwatch/tower.toml from configs/tower.example.toml if none exists (0640);
#   - /etc/towerwatch/credentials/ (0700, root) for the secrets systemd passes in;
#   - systemd/towerwatch.service, then `systemctl daemon-reload` and `enable`.
# It never overwrites an existing config or credential. `--root DIR` installs into a staging
# tree without touching users or systemd (used by the tests and for image builds).
set -euo pipefail

here="$(cd "$(dirname "$0")/.." && pwd)"
source_dir="$here"
wheel=""
find_links=""
root=""
start=0
skip_venv=0

usage() { sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'; }
die() { echo "install.sh: $*" >&2; exit 2; }

while [ $# -gt 0 ]; do
  case "$1" in
    --source) source_dir="${2:?--source needs a directory}"; shift 2 ;;
    --wheel) wheel="${2:?--wheel needs a file}"; shift 2 ;;
    --find-links) find_links="${2:?--find-links needs a directory}"; shift 2 ;;
    --root) root="${2:?--root needs a directory}"; shift 2 ;;
    --skip-venv) skip_venv=1; shift ;;
    --start) start=1; shift ;;
    -h|--help) usage; exit 0 ;;
    *) die "unknown option $1 (see --help)" ;;
  esac
done

[ -f "$source_dir/pyproject.toml" ] || die "$source_dir is not a towerwatch checkout"
[ -z "$wheel" ] || [ -f "$wheel" ] || die "wheel $wheel not found"
if [ -z "$root" ] && [ "$(id -u)" != 0 ]; then die "run as root (or with --root DIR)"; fi

prefix="$root/opt/towerwatch"
etc="$root/etc/towerwatch"
unitdir="$root/etc/systemd/system"
python="${PYTHON:-python3}"

# 1. user and group (not in a staging tree)
if [ -z "$root" ] && ! id towerwatch >/dev/null 2>&1; then
  useradd --system --user-group --home-dir /var/lib/towerwatch --no-create-home \
    --shell /usr/sbin/nologin towerwatch
  echo "created system user towerwatch"
fi

# 2. virtualenv and the package
install -d -m 0755 "$prefix" "$prefix/share"
if [ "$skip_venv" = 0 ]; then
  "$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
    || die "$python is older than 3.11"
  [ -x "$prefix/venv/bin/python" ] || "$python" -m venv "$prefix/venv"
  pip_args=(--quiet --upgrade)
  [ -z "$find_links" ] || pip_args+=(--no-index --find-links "$find_links")
  "$prefix/venv/bin/pip" install "${pip_args[@]}" pip
  "$prefix/venv/bin/pip" install "${pip_args[@]}" "${wheel:-$source_dir}"
  echo "installed towerwatch in $prefix/venv"
fi
install -m 0644 "$source_dir/README.md" "$prefix/share/README.md"
install -m 0644 "$source_dir/configs/tower.example.toml" "$prefix/share/tower.example.toml"

# 3. config and credentials: never overwritten
install -d -m 0750 "$etc"
install -d -m 0700 "$etc/credentials"
if [ ! -e "$etc/tower.toml" ]; then
  install -m 0640 "$source_dir/configs/tower.example.toml" "$etc/tower.toml"
  echo "wrote $etc/tower.toml from the example: edit hosts, views, conductors before starting"
fi
if [ -z "$root" ]; then chgrp towerwatch "$etc" "$etc/tower.toml"; fi
missing=()
for cred in camera-left-password camera-right-password api-admin-key; do
  [ -s "$etc/credentials/$cred" ] || missing+=("$cred")
done

# 4. the unit
install -d -m 0755 "$unitdir"
install -m 0644 "$source_dir/systemd/towerwatch.service" "$unitdir/towerwatch.service"
if [ -z "$root" ]; then
  systemctl daemon-reload
  systemctl enable towerwatch.service >/dev/null
  echo "enabled towerwatch.service"
fi

if [ ${#missing[@]} -gt 0 ]; then
  echo "missing credentials in $etc/credentials: ${missing[*]}"
  echo "  write each as one line, mode 0600, e.g.:"
  echo "  install -m 0600 /dev/stdin $etc/credentials/camera-left-password <<< 'PASSWORD'"
  echo "  (api-admin-key: any >= 32 random characters, e.g. from 'openssl rand -hex 32')"
fi
if [ "$start" = 1 ] && [ -z "$root" ]; then
  [ ${#missing[@]} -eq 0 ] || die "not starting: credentials missing"
  CREDENTIALS_DIRECTORY="$etc/credentials" \
    "$prefix/venv/bin/towerwatch" run --config "$etc/tower.toml" --check >/dev/null \
    || die "the config does not validate; see above"
  systemctl restart towerwatch.service
  echo "started towerwatch.service (journalctl -u towerwatch -f)"
fi
