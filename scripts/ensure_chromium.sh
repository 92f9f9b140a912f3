#!/usr/bin/env bash
# Install Debian's chromium for the browser test when it is missing and we may install packages.
# Never fails the build: without chromium the browser test is skipped and says why.
if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then
  exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
  echo "installing chromium for the browser test (apt-get) ..."
  export DEBIAN_FRONTEND=noninteractive
  (apt-get update -qq && apt-get install -y -qq chromium) >/tmp/tandem-chromium-install.log 2>&1 \
    || echo "could not install chromium (see /tmp/tandem-chromium-install.log); the browser test will be skipped"
else
  echo "chromium is not installed and cannot be installed here; the browser test will be skipped"
fi
exit 0
