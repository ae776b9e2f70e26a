#!/usr/bin/env bash
# Installs what sdvsearch needs besides the Rust toolchain: Eclipse SUMO (pinned), the
# Python packages the tests use as an independent MCAP writer/reader (and pyarrow, the
# writer of the Argoverse 2 fixtures, and DuckDB, the baseline of `cargo bench --bench
# duckdb`), Ray (the cluster engine of scripts/ray_index.py,
# whose tests start a local cluster), and Debian's
# Chromium, the headless browser the report tests open pages in.
set -euo pipefail
SUMO_VERSION="${SUMO_VERSION:-1.28.0}"
python3 -m pip install --quiet --disable-pip-version-check \
  "eclipse-sumo==${SUMO_VERSION}" \
  "foxglove-sdk==0.30.3" "mcap==1.6.0" "mcap-ros2-support==0.6.0" "mcap-protobuf-support==0.5.3" \
  "pyarrow==26.0.1" "ray==2.53.0" "duckdb==1.4.4"
# pyenv installs console scripts as shims; make sure they are visible now.
command -v pyenv >/dev/null 2>&1 && pyenv rehash || true
# Print the first line of the version without a pipe that could close early (with
# pipefail, `sumo --version | head -1` fails when head exits before sumo finishes writing).
sumo_version="$(sumo --version)"
echo "${sumo_version%%$'\n'*}"
if ! command -v chromium >/dev/null 2>&1; then
  SUDO=""
  [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get install -y --no-install-recommends chromium >/dev/null 2>&1 \
    || { $SUDO apt-get update >/dev/null && $SUDO apt-get install -y --no-install-recommends chromium >/dev/null; }
fi
chromium --version
