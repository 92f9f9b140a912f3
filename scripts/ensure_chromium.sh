#!/usr/bin/env bash
# Install Debian's chromium for the real-browser tests when it is missing (CI runs as root on a
# clean machine). Fails when it is missing and cannot be installed: the browser test is part of
# the suite, not optional. Set TANDEM_SKIP_BROWSER=1 to skip it knowingly instead.
set -u
if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then
  exit 0
fi
if [ "${TANDEM_SKIP_BROWSER:-0}" = "1" ]; then
  echo "chromium is missing; TANDEM_SKIP_BROWSER=1: the browser test will be skipped"
  exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
  echo "installing chromium for the browser test (apt-get) ..."
  export DEBIAN_FRONTEND=noninteractive
  if (apt-get update -qq && apt-get install -y -qq chromium) >/tmp/tandem-chromium-install.log 2>&1; then
    exit 0
  fi
  echo "could not install chromium (see /tmp/tandem-chromium-install.log)" >&2
  exit 1
fi
echo "chromium is not installed and cannot be installed here (needs root and apt-get);" >&2
echo "install it, or set TANDEM_SKIP_BROWSER=1 to skip the browser test knowingly" >&2
exit 1
