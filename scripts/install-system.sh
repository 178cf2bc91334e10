#!/usr/bin/env bash
# Installs the Debian packages graphmpc and its tests drive for real: a C compiler for the factor
# kernels (without one they run, slower, in CasADi's virtual machine), Chromium for the
# dashboard's browser test and openssl for `graphmpc certs` (the --secure PKI).
set -euo pipefail
need=()
command -v cc >/dev/null 2>&1 || need+=(gcc libc6-dev)
[ -x /usr/bin/chromium ] || need+=(chromium)
command -v openssl >/dev/null 2>&1 || need+=(openssl)
if [ ${#need[@]} -eq 0 ]; then exit 0; fi
if [ "$(id -u)" -ne 0 ]; then
  echo "install-system: need root to apt-get install ${need[*]}" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
