#!/usr/bin/env bash
# Create/refresh the project venv (.venv) from the pinned requirements.txt.
#
#   bash scripts/venv.sh      or      source scripts/venv.sh
#
# Creates .venv with python3.11 (else python3.12) when it is missing, and runs
# `pip install -r requirements.txt` only when requirements.txt changed since the last
# successful install (sha256 stamp in .venv/). Fast and silent when nothing changed.
# Safe to source: it sets no shell options and defines nothing that outlives it.

_bcmhe_venv() {
    local root venv req stamp want have py cand lock fd=''
    root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)" || return 1
    venv="$root/.venv"
    req="$root/requirements.txt"
    stamp="$venv/.requirements.sha256"

    if [[ ! -f "$req" ]]; then
        echo "venv.sh: $req not found" >&2
        return 1
    fi
    want="$(sha256sum "$req" | cut -d' ' -f1)" || return 1

    # Fast path: venv present and stamp matches.
    if [[ -x "$venv/bin/python" && -f "$stamp" ]] && [[ "$(<"$stamp")" == "$want" ]]; then
        return 0
    fi

    # Serialise concurrent callers (e.g. test.sh and main.sh started together).
    if command -v flock >/dev/null 2>&1; then
        lock="${TMPDIR:-/tmp}/bcmhe-venv-$(printf '%s' "$root" | sha256sum | cut -c1-16).lock"
        exec {fd}>"$lock" && flock "$fd"
    fi

    local rc=0
    if [[ ! -x "$venv/bin/python" ]]; then
        py=''
        for cand in python3.11 python3.12 python3; do
            # `command -v` is not enough: a pyenv shim exists even when the version does not.
            if command -v "$cand" >/dev/null 2>&1 &&
                "$cand" -c 'import sys; sys.exit(sys.version_info[:2] not in ((3, 11), (3, 12)))' \
                    >/dev/null 2>&1; then
                py="$cand"
                break
            fi
        done
        if [[ -z "$py" ]]; then
            echo "venv.sh: need python3.11 or python3.12 to create $venv, found neither on PATH" >&2
            rc=1
        else
            echo "venv.sh: creating $venv with $py ($("$py" -V 2>&1))" >&2
            if ! "$py" -m venv "$venv"; then
                echo "venv.sh: '$py -m venv' failed (on Debian/Ubuntu: apt install ${py}-venv)" >&2
                rm -rf "$venv"
                rc=1
            fi
        fi
    fi

    if [[ $rc -eq 0 ]]; then
        have=''
        [[ -f "$stamp" ]] && have="$(<"$stamp")"
        if [[ "$have" != "$want" ]]; then
            echo "venv.sh: installing requirements.txt into $venv ..." >&2
            if "$venv/bin/python" -m pip install --quiet --disable-pip-version-check \
                    --no-input -r "$req"; then
                printf '%s\n' "$want" >"$stamp"
            else
                echo "venv.sh: pip install -r $req failed (see the errors above)" >&2
                rc=1
            fi
        fi
    fi

    [[ -n "$fd" ]] && exec {fd}>&-
    return $rc
}

if [[ "${BASH_SOURCE[0]}" == "$0" ]]; then
    _bcmhe_venv
    exit $?
elif _bcmhe_venv; then
    unset -f _bcmhe_venv
    return 0
else
    unset -f _bcmhe_venv
    return 1
fi
