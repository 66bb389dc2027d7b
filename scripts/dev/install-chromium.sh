#!/usr/bin/env bash
# Installs headless Chromium for the page test (crates/depthkit-cli/tests/serve_page.rs): the
# Debian package `chromium`, as root. Does nothing when the browser runs already
# (/usr/bin/chromium, or $SERVE_PAGE_CHROMIUM when set).
set -euo pipefail

if "${SERVE_PAGE_CHROMIUM:-/usr/bin/chromium}" --version >/dev/null 2>&1; then
  exit 0
fi
if [ "$(id -u)" != 0 ]; then
  echo "install-chromium.sh: run it as root (apt-get install chromium)" >&2
  exit 1
fi
if ! command -v apt-get >/dev/null; then
  echo "install-chromium.sh: no apt-get: install Chromium with your system's package manager," \
    "or set SERVE_PAGE_CHROMIUM to a Chromium binary" >&2
  exit 1
fi
echo "install-chromium.sh: installing Debian's chromium package"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -q chromium >/dev/null
/usr/bin/chromium --version
