#!/usr/bin/env bash
# System library open3d needs (libusb-1.0). Installs it with apt-get when missing.
set -euo pipefail
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
  echo "atlas setup: libusb-1.0 is missing and apt-get is not available; install libusb-1.0 with your package manager" >&2
  exit 1
fi
SUDO=""
if [ "$(id -u)" != "0" ]; then SUDO="sudo"; fi
echo "atlas setup: installing libusb-1.0-0 (needed by open3d)"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
