#!/usr/bin/env bash
# Debian's SUMO (1.15 on bookworm): binaries in /usr/bin, libsumo/traci/sumolib for /usr/bin/python3.
# Used by .ci/run (the Debian leg) and by the Dockerfile.
set -euo pipefail
SUDO=""
if [ "$(id -u)" != "0" ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -q
$SUDO apt-get install -y -q --no-install-recommends sumo sumo-tools python3-venv python3-pip
