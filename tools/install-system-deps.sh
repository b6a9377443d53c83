#!/usr/bin/env bash
# Debian packages the tests need beyond PyPI: a JACK server with its dummy driver for the
# live-input tests (tests/test_stream.py), PortAudio for sounddevice, libsndfile for
# soundfile. Installs only what is missing; as root directly, otherwise through sudo.
set -euo pipefail
deb_pkgs="jackd2 libportaudio2 libsndfile1 jack-tools espeak-ng sox"
missing_pkgs=$(for p in $deb_pkgs; do dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "ok installed" || echo "$p"; done)
if [ -n "$missing_pkgs" ]; then
    as_root=$([ "$(id -u)" -eq 0 ] && echo "" || echo "sudo")
    echo "installing Debian packages:" $missing_pkgs
    $as_root env DEBIAN_FRONTEND=noninteractive apt-get update -qq >/dev/null
    # shellcheck disable=SC2086
    $as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $missing_pkgs >/dev/null
fi
