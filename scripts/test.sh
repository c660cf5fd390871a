#!/usr/bin/env bash
# The test command of README.md: lint, then the test suite, in a fresh virtual environment.
#   bash scripts/test.sh            SUMO 1.28 from PyPI (eclipse-sumo, libsumo) in .venv
#   bash scripts/test.sh --debian   Debian's SUMO (install it with scripts/install_debian_sumo.sh) in .venv-debian
# Extra arguments go to pytest, e.g. `bash scripts/test.sh -m slow`; the tests run in one process per core
# (pytest-xdist's `-n auto`) unless they name `-n`, e.g. `-n 0` for one process. TEST_EXTRAS adds extras of pyproject.toml to
# the install, e.g. `TEST_EXTRAS=sb3,rllib,benchmarl bash scripts/test.sh -m e2e` runs the other libraries' examples.
set -euo pipefail
cd "$(dirname "$0")/.."

# pip install, through uv: the same packages in a tenth of the time (a fresh venv with every extra of the default
# tier: 24 s against pip's 314 s on a 2-core machine). uv does not read pip's configuration, so pip's find-links,
# constraints and existing extra indexes (where a machine keeps wheels, e.g. the CPU build of torch) are passed
# on. Where uv cannot be had, pip does it.
install() {
    local python=$1
    shift
    if "$python" -m pip install -q uv 2>/dev/null; then
        local options=() key value
        while IFS= read -r line; do
            key=${line#*.}
            key=${key%%=*}
            value=${line#*=\'}
            value=${value%\'}
            for item in $value; do
                case "$key" in
                    find-links) options+=(--find-links "$item") ;;
                    constraint) options+=(--constraint "$item") ;;
                    extra-index-url)
                        # pip skips a local index that is not there; uv would stop
                        if [[ $item != file://* || -d ${item#file://} ]]; then options+=(--extra-index-url "$item"); fi ;;
                esac
            done
        done < <("$python" -m pip config list 2>/dev/null | grep -E "^(global|install|:env:)\.(find-links|constraint|extra-index-url)=")
        # pip takes the best match over all indexes, uv by default the first index that has the package
        if "$python" -m uv pip install -q --python "$python" --index-strategy unsafe-best-match "${options[@]}" "$@"; then
            return
        fi
        echo "uv could not install the packages; pip installs them" >&2
    fi
    "$python" -m pip install -q "$@"
}

if [ "${1:-}" = "--debian" ]; then
    shift
    venv=.venv-debian
    # Debian's libsumo is built for /usr/bin/python3 and lives in its dist-packages
    [ -x "$venv/bin/python" ] || /usr/bin/python3 -m venv --system-site-packages "$venv"
    install "$venv/bin/python" -e ".[test,ray,video${TEST_EXTRAS:+,$TEST_EXTRAS}]"
else
    venv=.venv
    [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
    install "$venv/bin/python" -e ".[sumo,test,ray,video${TEST_EXTRAS:+,$TEST_EXTRAS}]"
fi
"$venv/bin/ruff" check .
"$venv/bin/ruff" format --check .
"$venv/bin/marl-hss-sumo" doctor
# one shielded episode: in a fresh checkout this compiles the kernels into numba's disk cache (about 20 s), as
# any first command does, so no test pays it
"$venv/bin/marl-hss-sumo" stress --episodes 1 > /dev/null
workers=(-n auto)
for arg in "$@"; do
    case "$arg" in -n|-n*|--numprocesses*) workers=() ;; esac
done
"$venv/bin/python" -m pytest "${workers[@]}" "$@"
