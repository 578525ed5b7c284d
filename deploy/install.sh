#!/usr/bin/env bash
# Install companion as a systemd service on a Jetson / Raspberry Pi class computer (run as root from a checkout).
set -euo pipefail
src=$(cd "$(dirname "$0")/.." && pwd)
prefix=/opt/companion
# companion needs Python >= 3.11 (asyncio.TaskGroup); Ubuntu 22.04 / JetPack 6's python3 is 3.10.
# PYTHON names the interpreter; by default the newest python3.x on the PATH.
py=${PYTHON:-}
if [ -z "$py" ]; then
  for c in python3.13 python3.12 python3.11 python3; do
    if command -v "$c" >/dev/null 2>&1; then py=$c; break; fi
  done
fi
if [ -z "$py" ] || ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
  echo "install.sh: ${py:-python3}: $("${py:-python3}" -V 2>&1 || echo 'not found'); companion needs Python >= 3.11" \
    "(install python3.11 and python3.11-venv, or set PYTHON=/path/to/python3.11)" >&2
  exit 1
fi
id -u companion >/dev/null 2>&1 || useradd --system --home /var/lib/companion --shell /usr/sbin/nologin \
  --groups video,dialout,plugdev companion
apt-get install -y "$(basename "$py")-venv" libusb-1.0-0
"$py" -m venv "$prefix/venv"
"$prefix/venv/bin/pip" install --upgrade pip
"$prefix/venv/bin/pip" install "$src[realsense]" || "$prefix/venv/bin/pip" install "$src"
install -d -m 0755 /etc/companion
[ -f /etc/companion/config.yaml ] || install -m 0644 "$src/deploy/config.yaml" /etc/companion/config.yaml
"$prefix/venv/bin/companion" config check --without-key /etc/companion/config.yaml
install -m 0644 "$src/deploy/99-realsense-d455.rules" /etc/udev/rules.d/99-realsense-d455.rules
udevadm control --reload-rules && udevadm trigger || true
install -m 0644 "$src/deploy/companion.service" /etc/systemd/system/companion.service
systemctl daemon-reload
systemctl enable companion.service
echo "installed; put the signing key in /etc/companion/mavlink.key (mode 0600, owner companion),"
echo "then: systemctl start companion && journalctl -u companion -f"
