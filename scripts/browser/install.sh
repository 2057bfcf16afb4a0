#!/usr/bin/env bash
# Make Chromium and its chromedriver available for `make browser-test`: Debian's chromium and
# chromium-driver, installed with apt-get only when either command is missing (as root, or
# through sudo). Nothing to do when both are there.
set -euo pipefail

missing=()
command -v chromium >/dev/null 2>&1 || missing+=(chromium)
command -v chromedriver >/dev/null 2>&1 || missing+=(chromium-driver)
if [ ${#missing[@]} -eq 0 ]; then
  echo "install.sh: chromium and chromedriver are installed" >&2
  exit 0
fi

if [ "$(id -u)" = 0 ]; then
  as_root() { "$@"; }
elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
  as_root() { sudo -n "$@"; }
else
  echo "install.sh: ${missing[*]} missing, and installing them needs root or sudo:" >&2
  echo "  apt-get install ${missing[*]}   (as root), then rerun make browser-test" >&2
  exit 2
fi

if ! command -v apt-get >/dev/null 2>&1; then
  echo "install.sh: no apt-get here: install Chromium and a chromedriver of the same version" >&2
  echo "  so that 'chromium' and 'chromedriver' are on PATH, then rerun make browser-test" >&2
  exit 2
fi

echo "install.sh: installing ${missing[*]} from Debian" >&2
as_root apt-get update -qq
as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
for command in chromium chromedriver; do
  command -v "$command" >/dev/null 2>&1 || {
    echo "install.sh: $command is still missing after apt-get install" >&2
    exit 1
  }
done
echo "install.sh: $(chromium --version 2>/dev/null | head -1), $(chromedriver --version | head -1)" >&2
