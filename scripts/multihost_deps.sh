#!/usr/bin/env bash
# What the multihost tests need besides Python: iproute2's `ip` (namespaces, veth, a bridge) and iptables
# (packet loss in a namespace). As root, installs what is missing from Debian's packages; otherwise it
# only says what is missing (the group is then skipped by `make test`, and fails under make test-multihost).
set -euo pipefail
missing=()
command -v ip >/dev/null || missing+=(iproute2)
command -v iptables >/dev/null || missing+=(iptables)
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
  echo "multihost tests: missing ${missing[*]} (install them as root, or the multihost group cannot run)" >&2
  exit 0
fi
export DEBIAN_FRONTEND=noninteractive
echo "multihost tests: installing ${missing[*]}"
apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null 2>&1 \
  || { apt-get update -qq >/dev/null && apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null; }
