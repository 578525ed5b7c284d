#!/usr/bin/env bash
# Install companion as a systemd service on a Jetson / Raspberry Pi class computer (run as root from a checkout).
set -euo pipefail
src=$(cd "$(dirname "$0")/.." && pwd)
prefix=/opt/companion
id -u companion >/dev/null 2>&1 || useradd --system --home /var/lib/companion --shell /usr/sbin/nologin \
  --groups video,dialout,plugdev companion
apt-get install -y python3-venv libusb-1.0-0
python3 -m venv "$prefix/venv"
"$prefix/venv/bin/pip" install --upgrade pip
"$prefix/venv/bin/pip" install "$src[realsense]" || "$prefix/venv/bin/pip" install "$src"
install -d -m 0755 /etc/companion
[ -f /etc/companion/config.yaml ] || install -m 0644 "$src/deploy/config.yaml" /etc/companion/config.yaml
"$prefix/venv/bin/companion" config check /etc/companion/config.yaml
install -m 0644 "$src/deploy/99-realsense-d455.rules" /etc/udev/rules.d/99-realsense-d455.rules
udevadm control --reload-rules && udevadm trigger || true
install -m 0644 "$src/deploy/companion.service" /etc/systemd/system/companion.service
systemctl daemon-reload
systemctl enable companion.service
echo "installed; put the signing key in /etc/companion/mavlink.key (mode 0600, owner companion),"
echo "then: systemctl start companion && journalctl -u companion -f"
