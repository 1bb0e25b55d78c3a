#!/usr/bin/env bash
# Install a headless browser for .ci/browser_check.py: Debian's chromium and its matching
# chromedriver (same source package, so their versions always agree). Idempotent and quiet:
# does nothing when both binaries are already there. Needs root (CI runs as root) and apt.
# The Python side (selenium) is installed by the caller into its venv:
#   python -m pip install "selenium>=4.20,<5"   (the same range as .ci/run)
set -euo pipefail

have() { [ -x "/usr/bin/chromium" ] && [ -x "/usr/bin/chromedriver" ]; }

if have; then
    exit 0
fi

if [ "$(id -u)" -ne 0 ]; then
    echo "install_browser.sh: chromium/chromedriver missing and not root; run as root" >&2
    exit 1
fi

export DEBIAN_FRONTEND=noninteractive
log="$(mktemp)"
trap 'rm -f "$log"' EXIT
if ! { apt-get update -qq \
        && apt-get install -y -qq --no-install-recommends chromium chromium-driver; } \
        >"$log" 2>&1; then
    echo "install_browser.sh: apt-get failed:" >&2
    tail -n 30 "$log" >&2
    exit 1
fi

if ! have; then
    echo "install_browser.sh: chromium installed but /usr/bin/chromium or /usr/bin/chromedriver" \
        "is missing" >&2
    exit 1
fi
