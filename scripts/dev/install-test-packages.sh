#!/usr/bin/env bash
# Installs the Debian packages some tests use, as root, when they are missing:
# - `chromium`, headless, for the page test (crates/depthkit-cli/tests/serve_page.rs); present
#   when /usr/bin/chromium (or $SERVE_PAGE_CHROMIUM) runs;
# - `ffmpeg`, for the video tests of other encoders and formats
#   (crates/depthkit-cli/tests/video_cli.rs), which skip themselves without it.
# Does nothing when both are there.
set -euo pipefail

missing=()
if ! "${SERVE_PAGE_CHROMIUM:-/usr/bin/chromium}" --version >/dev/null 2>&1; then
  missing+=(chromium)
fi
if ! command -v ffmpeg >/dev/null || ! command -v ffprobe >/dev/null; then
  missing+=(ffmpeg)
fi
if [ ${#missing[@]} = 0 ]; then
  exit 0
fi
if [ "$(id -u)" != 0 ]; then
  echo "install-test-packages.sh: run it as root (apt-get install ${missing[*]})" >&2
  exit 1
fi
if ! command -v apt-get >/dev/null; then
  echo "install-test-packages.sh: no apt-get: install ${missing[*]} with your system's package" \
    "manager (or set SERVE_PAGE_CHROMIUM to a Chromium binary)" >&2
  exit 1
fi
echo "install-test-packages.sh: installing Debian's ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -q "${missing[@]}" >/dev/null
for p in "${missing[@]}"; do
  case $p in
    chromium) /usr/bin/chromium --version ;;
    ffmpeg) ffmpeg -version | head -1 ;;
  esac
done
