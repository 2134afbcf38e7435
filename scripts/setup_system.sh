#!/usr/bin/env bash
# open3d needs libusb-1.0 at import time; without it kiss-icp hides the failure
# behind "File format not supported". Install it when we can, explain when we cannot.
set -eu
# Headless Chromium for the live-map page test (optional: that test skips without it).
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1 && [ ! -x /usr/bin/chromium ]; then
  echo "installing chromium (live map page test)"
  (apt-get install -y -qq chromium >/dev/null 2>&1 || (apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq chromium >/dev/null 2>&1)) \
    || echo "graphloc: could not install chromium; the browser test will be skipped" >&2
fi
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
  echo "installing libusb-1.0-0 (needed by open3d)"
  (apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1) || (apt-get update -qq >/dev/null && apt-get install -y -qq libusb-1.0-0 >/dev/null)
else
  echo "graphloc: open3d needs the system library libusb-1.0.so.0." >&2
  echo "  Debian/Ubuntu: sudo apt-get install libusb-1.0-0   Fedora: sudo dnf install libusb1" >&2
  exit 1
fi
