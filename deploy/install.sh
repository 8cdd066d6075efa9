#!/usr/bin/env bash
# Install rockstep on the robot: service user, venv under /opt, config under /etc, systemd unit,
# udev rule. Idempotent: a second run changes nothing and says so. Run from a source checkout.
#
#   sudo deploy/install.sh                      install on this machine
#   sudo deploy/install.sh --enable             ... and enable the service at boot
#   deploy/install.sh --dry-run                 print every action, change nothing
#   deploy/install.sh --root /tmp/img --skip-venv   stage the files under /tmp/img
#   sudo deploy/install.sh --wheelhouse DIR     offline: pip installs only from DIR
#                                               (made on a networked machine with `pip wheel -w DIR .`)
#
# A venv is not relocatable (its scripts name its own path), so with --root the venv's scripts
# point inside DIR: build the venv on the robot itself, or stage with --skip-venv.
set -euo pipefail

PREFIX=/opt/rockstep
VENV=$PREFIX/venv
CONF_DIR=/etc/rockstep
UNIT=/etc/systemd/system/rockstep.service
RULES=/etc/udev/rules.d/99-rockstep.rules
SYSUSERS=/usr/lib/sysusers.d/rockstep.conf
USER_NAME=rockstep
HOME_DIR=/var/lib/rockstep

ROOT=/
DRY=0
SKIP_VENV=0
ENABLE=0
WHEELHOUSE=
PYTHON=${PYTHON:-python3}
SRC=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)

usage() {
    sed -n '2,14p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
    echo "options: --root DIR  --dry-run  --skip-venv  --wheelhouse DIR  --python PY  --enable"
}

while [ $# -gt 0 ]; do
    case $1 in
        --root) ROOT=${2:?--root needs a directory}; shift 2 ;;
        --root=*) ROOT=${1#--root=}; shift ;;
        --dry-run|-n) DRY=1; shift ;;
        --skip-venv) SKIP_VENV=1; shift ;;
        --wheelhouse) WHEELHOUSE=${2:?--wheelhouse needs a directory}; shift 2 ;;
        --python) PYTHON=${2:?--python needs an interpreter}; shift 2 ;;
        --enable) ENABLE=1; shift ;;
        -h|--help) usage; exit 0 ;;
        *) echo "install.sh: unknown option $1" >&2; usage >&2; exit 2 ;;
    esac
done

case $ROOT in /*) ;; *) ROOT=$(pwd)/$ROOT ;; esac
ROOT=${ROOT%/}
STAGED=0
[ -n "$ROOT" ] && STAGED=1

if [ $DRY -eq 0 ] && [ $STAGED -eq 0 ] && [ "$(id -u)" -ne 0 ]; then
    echo "install.sh: installing into / needs root (or use --dry-run, or --root DIR)" >&2
    exit 1
fi
for f in deploy/rockstep.service deploy/99-rockstep.rules deploy/rockstep.toml pyproject.toml; do
    [ -f "$SRC/$f" ] || { echo "install.sh: $SRC/$f missing: run from a rockstep checkout" >&2; exit 1; }
done

say() { echo "install.sh: $*"; }
run() {
    echo "+ $*"
    [ $DRY -eq 1 ] || "$@"
}
at() { printf '%s%s' "$ROOT" "$1"; }   # a path inside the target root

# Install a file only when its content differs, so a re-run shows what (if anything) changed.
put() {
    local src=$1 dst mode=$3
    dst=$(at "$2")
    if [ -f "$dst" ] && cmp -s "$src" "$dst"; then
        say "unchanged $2"
    else
        run install -D -m "$mode" "$src" "$dst"
    fi
}

TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
[ $DRY -eq 1 ] && say "dry run: nothing is changed"
[ $STAGED -eq 1 ] && say "staged install under $ROOT"

# 1. the service user, declared for systemd-sysusers (so an image recreates it at boot)
printf 'u %s - "rockstep quadruped controller" %s\n' "$USER_NAME" "$HOME_DIR" > "$TMP/sysusers.conf"
put "$TMP/sysusers.conf" "$SYSUSERS" 0644
if [ -f "$(at /etc/passwd)" ] && grep -q "^$USER_NAME:" "$(at /etc/passwd)"; then
    say "user $USER_NAME exists"
elif command -v systemd-sysusers >/dev/null; then
    [ -d "$(at /etc)" ] || run mkdir -p "$(at /etc)"
    if [ $STAGED -eq 1 ]; then
        run systemd-sysusers --root="$ROOT" "$TMP/sysusers.conf"
    else
        run systemd-sysusers "$TMP/sysusers.conf"
    fi
elif command -v useradd >/dev/null; then
    root_opt=()
    [ $STAGED -eq 1 ] && root_opt=(--root "$ROOT")
    run useradd "${root_opt[@]}" --system --user-group --home-dir "$HOME_DIR" --no-create-home \
        --shell /usr/sbin/nologin "$USER_NAME"
else
    echo "install.sh: neither systemd-sysusers nor useradd found: create user $USER_NAME yourself" >&2
    exit 1
fi

# 2. the program: a venv under /opt with rockstep and its runtime dependencies
put "$SRC/README.md" "$PREFIX/README.md" 0644
if [ $SKIP_VENV -eq 1 ]; then
    say "venv skipped (--skip-venv)"
else
    if [ -x "$(at "$VENV")/bin/python" ]; then
        say "venv $VENV exists"
    else
        "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null ||
            { echo "install.sh: $PYTHON is not Python >= 3.11 (use --python)" >&2; exit 1; }
        run "$PYTHON" -m venv "$(at "$VENV")"
    fi
    pip_opt=(--quiet --disable-pip-version-check)
    [ -n "$WHEELHOUSE" ] && pip_opt+=(--no-index --find-links "$WHEELHOUSE")
    # Not editable: the service must not run whatever the checkout holds tomorrow. A git checkout
    # installs its committed HEAD; either way the build happens in a copy, not in the checkout.
    if git -C "$SRC" rev-parse --verify -q HEAD >/dev/null 2>&1; then
        say "installing rockstep $(git -C "$SRC" describe --always --dirty) (committed HEAD)"
        run mkdir -p "$TMP/src"
        echo "+ git -C $SRC archive HEAD | tar -x -C $TMP/src"
        [ $DRY -eq 1 ] || git -C "$SRC" archive HEAD | tar -x -C "$TMP/src"
    else
        echo "+ tar -c --exclude=.venv --exclude=build -C $SRC . | tar -x -C $TMP/src"
        [ $DRY -eq 1 ] || { mkdir -p "$TMP/src" &&
            tar -c --exclude=.venv --exclude=build --exclude='*.egg-info' -C "$SRC" . | tar -x -C "$TMP/src"; }
    fi
    # No extras: the robot runs without the simulator (pybullet is the `sim` extra).
    run "$(at "$VENV")/bin/python" -m pip install "${pip_opt[@]}" --upgrade "$TMP/src"
fi

# 3. the configuration: the example always, the live file only if there is none yet
put "$SRC/deploy/rockstep.toml" "$CONF_DIR/rockstep.toml.example" 0644
if [ -f "$(at "$CONF_DIR/rockstep.toml")" ]; then
    say "kept $CONF_DIR/rockstep.toml (compare with rockstep.toml.example)"
else
    run install -D -m 0644 "$SRC/deploy/rockstep.toml" "$(at "$CONF_DIR/rockstep.toml")"
    say "edit $CONF_DIR/rockstep.toml: [driver] kind = \"serial\" or \"can\" on the robot"
fi

# 4. the unit and the udev rule
put "$SRC/deploy/rockstep.service" "$UNIT" 0644
put "$SRC/deploy/99-rockstep.rules" "$RULES" 0644

# 5. tell the running system (not for a staged root)
if [ $STAGED -eq 1 ]; then
    say "staged: no daemon-reload, udev reload or enable"
else
    if [ -d /run/systemd/system ]; then
        run systemctl daemon-reload
        [ $ENABLE -eq 1 ] && run systemctl enable rockstep.service
    else
        say "systemd is not running here: no daemon-reload"
    fi
    if command -v udevadm >/dev/null && [ -d /run/udev ]; then
        run udevadm control --reload-rules
        run udevadm trigger --subsystem-match=tty
    fi
    if [ $SKIP_VENV -eq 0 ] && [ $DRY -eq 0 ]; then
        run "$VENV/bin/rockstep" serve --check --config "$CONF_DIR/rockstep.toml"
    fi
fi
say "done. Start: systemctl start rockstep; logs: journalctl -u rockstep -f"
