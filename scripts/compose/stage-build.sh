#!/usr/bin/env bash
# Stage what this machine has and the image build cannot fetch into docker/build/ (ignored by
# git): a local CPU torch wheel from pip's find-links, and the CA bundle pip trusts (PIP_CERT or
# pip's `cert`), for networks that re-sign TLS. Prints the TORCH_INDEX_URL the build should use:
# empty when the local wheel is staged, PyTorch's CPU index otherwise. Staged files are noted in
# $state/created so cleanup removes exactly those.
set -euo pipefail
state=${SLR_COMPOSE_STATE:-build/compose}
mkdir -p "$state" docker/build/wheels docker/build/ca
pip_config() { python3 -m pip config get "$1" 2>/dev/null || true; }

links="${PIP_FIND_LINKS:-} $(pip_config global.find-links)"
wheel=""
for dir in $links; do
  dir=${dir#file://}
  [ -d "$dir" ] || continue
  found=$(ls "$dir"/torch-2.13.0+cpu-cp311-*.whl 2>/dev/null | head -n1 || true)
  [ -n "$found" ] && { wheel=$found; break; }
done
if [ -n "$wheel" ]; then
  target=docker/build/wheels/$(basename "$wheel")
  if [ ! -f "$target" ]; then
    cp "$wheel" "$target"
    echo "file $target" >>"$state/created"
  fi
  echo "stage-build.sh: staged $(basename "$wheel")" >&2
fi

cert=${PIP_CERT:-$(pip_config global.cert)}
if [ -n "$cert" ] && [ -f "$cert" ] && [ ! -f docker/build/ca/pip-ca.crt ]; then
  cp "$cert" docker/build/ca/pip-ca.crt
  echo "file docker/build/ca/pip-ca.crt" >>"$state/created"
  echo "stage-build.sh: staged pip's CA bundle $cert" >&2
fi

if [ -n "$wheel" ]; then echo ""; else echo "https://download.pytorch.org/whl/cpu"; fi
