#!/usr/bin/env bash
# Install wormd on a Debian-like robot computer: user, venv, config, systemd unit, udev rule.
#
# On the real system (as root): creates the system user wormd (group wormd), a venv in
# /opt/wormd/venv with the project pip-installed, /etc/wormd/wormd.yaml (never overwriting an
# existing one), the unit and the udev rule; reloads udev and systemd and enables wormd.
#
# With --root DIR (or DESTDIR=DIR) every file is written under DIR instead, and the steps that
# change the running system (useradd, chown, udevadm, systemctl) are printed, not run: for a
# staging tree or an image. With --dry-run nothing is written or run, every step is printed.
set -euo pipefail

readonly PROG=install.sh
readonly USER_NAME=wormd
readonly PREFIX=/opt/wormd
readonly VENV=$PREFIX/venv
readonly CONFIG_DIR=/etc/wormd
readonly CONFIG=$CONFIG_DIR/wormd.yaml
readonly STATE_DIR=/var/lib/wormd
readonly UNIT_DIR=/etc/systemd/system
readonly UNIT_NAME=wormd.service
readonly RULES_DIR=/etc/udev/rules.d
readonly RULES_NAME=99-wormd-rs485.rules

usage() {
    cat <<EOF
usage: $PROG [--root DIR] [--dry-run] [--no-venv] [--start] [--adapter-serial SERIAL] [SOURCE]

Install wormd from SOURCE (a checkout of the project; default: the repository this script is
in) as the systemd service $UNIT_NAME.

  --root DIR   write every file under DIR (also: DESTDIR=DIR); print, do not run, the steps
               that change the running system (useradd, chown, udevadm, systemctl)
  --dry-run    print every step, change nothing (needs no root)
  --no-venv    do not create $VENV or pip-install the project (e.g. already done)
  --start      also (re)start the service (default: enable only, it starts at next boot)
  --adapter-serial SERIAL
               the USB-RS485 adapter's serial number, which the udev rule pins (find it:
               udevadm info --attribute-walk --name=/dev/ttyUSB0 | grep serial); without it
               the installed rule matches no adapter until you set it
  -h, --help   this text

Environment: PYTHON (default python3, >= 3.11) makes the venv; pip honours its usual
variables (PIP_INDEX_URL, PIP_FIND_LINKS, ...) for an offline wheelhouse.
An existing $CONFIG is never overwritten: the shipped one is put beside it as wormd.yaml.new.
EOF
}

die() {
    printf '%s: %s\n' "$PROG" "$*" >&2
    exit 1
}

usage_error() {
    printf '%s: %s (see %s --help)\n' "$PROG" "$*" "$PROG" >&2
    exit 2
}

say() {
    printf '%s\n' "$*"
}

show() {
    # Print a command, quoted so that it can be pasted into a shell.
    local prefix=$1
    shift
    printf '%s' "$prefix"
    printf ' %q' "$@"
    printf '\n'
}

# A step that writes under the root prefix: run, except in a dry run.
run() {
    if [[ $dry_run == 1 ]]; then
        show "would run:" "$@"
    else
        "$@"
    fi
}

# A step that changes the running system: run only when installing for real into /.
run_system() {
    if [[ $dry_run == 1 ]]; then
        show "would run:" "$@"
    elif [[ -n $root ]]; then
        show "on the target, run:" "$@"
    else
        "$@"
    fi
}

root=${DESTDIR:-}
dry_run=0
make_venv=1
start=0
adapter_serial=
adapter_serial_given=0
source_dir=

while (($# > 0)); do
    case $1 in
    -h | --help)
        usage
        exit 0
        ;;
    --root)
        (($# >= 2)) || usage_error "--root needs a directory"
        root=$2
        shift
        ;;
    --root=*) root=${1#--root=} ;;
    --dry-run) dry_run=1 ;;
    --no-venv) make_venv=0 ;;
    --start) start=1 ;;
    --adapter-serial)
        (($# >= 2)) || usage_error "--adapter-serial needs the adapter's serial number"
        adapter_serial=$2
        adapter_serial_given=1
        shift
        ;;
    --adapter-serial=*)
        adapter_serial=${1#--adapter-serial=}
        adapter_serial_given=1
        ;;
    -*) usage_error "unknown option $1" ;;
    *)
        [[ -z $source_dir ]] || usage_error "only one SOURCE directory, got '$source_dir' and '$1'"
        source_dir=$1
        ;;
    esac
    shift
done

if [[ $adapter_serial_given == 1 && ! $adapter_serial =~ ^[A-Za-z0-9._-]+$ ]]; then
    usage_error "--adapter-serial takes letters, digits, '.', '_' and '-', got '$adapter_serial'"
fi

# A root of "/" is the real system; a relative one is taken from here.
root=${root%/}
if [[ -n $root && $root != /* ]]; then
    root=$PWD/$root
fi

if [[ -z $root && $dry_run == 0 && $(id -u) != 0 ]]; then
    die "installing into / needs root: run it with sudo (or use --root DIR or --dry-run)"
fi

if [[ -z $source_dir ]]; then
    source_dir=$(cd -- "$(dirname -- "${BASH_SOURCE[0]}")/.." && pwd)
fi
[[ -d $source_dir ]] || die "source directory $source_dir does not exist"
source_dir=$(cd -- "$source_dir" && pwd)

unit_src=$source_dir/systemd/$UNIT_NAME
rules_src=$source_dir/deploy/$RULES_NAME
config_src=$source_dir/deploy/wormd.yaml
for required in "$source_dir/pyproject.toml" "$unit_src" "$rules_src" "$config_src"; do
    [[ -f $required ]] || die "$required is missing: SOURCE must be a complete wormd checkout"
done

if [[ -z $root && $dry_run == 0 ]]; then
    for tool in getent useradd usermod groupadd systemctl udevadm; do
        command -v "$tool" >/dev/null ||
            die "$tool not found: this needs a Debian-like system with systemd (or use --root DIR)"
    done
fi

python=${PYTHON:-python3}
if [[ $make_venv == 1 ]]; then
    command -v "$python" >/dev/null ||
        die "$python not found: install python3 (3.11 or newer) or set PYTHON"
    "$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' ||
        die "$python is older than 3.11: set PYTHON to a Python 3.11 or newer"
    "$python" -c 'import venv, ensurepip' 2>/dev/null ||
        die "$python cannot make a venv with pip: apt-get install python3-venv"
fi

say "installing wormd from $source_dir into ${root:-/}"

# --- user: system account, no login; the udev rule gives it the adapter's node ---------------
if getent passwd "$USER_NAME" >/dev/null 2>&1 && [[ -z $root ]]; then
    say "user $USER_NAME exists"
else
    run_system useradd --system --user-group \
        --home-dir "$STATE_DIR" --no-create-home --shell /usr/sbin/nologin \
        --comment "wormd robot daemon" "$USER_NAME"
fi

# --- venv and the project ----------------------------------------------------------------------
if [[ $make_venv == 1 ]]; then
    run "$python" -m venv "$root$VENV"
    run "$root$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "$source_dir"
    if [[ -n $root && $dry_run == 0 ]]; then
        # A venv writes its own absolute path into its scripts (shebangs, activate): make them
        # name the path they will have on the target. Symlinks (bin/python) are left alone.
        mapfile -d '' staged < <(find "$root$VENV/bin" "$root$VENV/pyvenv.cfg" -maxdepth 1 \
            -type f -exec grep -lZF -- "$root$VENV" {} + || true)
        if ((${#staged[@]} > 0)); then
            sed -i -e "s|$root$VENV|$VENV|g" -- "${staged[@]}"
        fi
        say "note: the staged venv uses $python's interpreter: the target needs the same one"
    fi
    for script in wormd wormd-safe-stop; do  # the unit's ExecStart and ExecStopPost
        if [[ $dry_run == 0 && ! -x $root$VENV/bin/$script ]]; then
            die "$VENV/bin/$script was not installed: the project must declare a $script console script"
        fi
    done
else
    say "skipping the venv (--no-venv): $UNIT_NAME runs $VENV/bin/wormd, which must exist"
fi

# --- config: install once, never overwrite ----------------------------------------------------
run install -d -m 0755 "$root$CONFIG_DIR"
if [[ -e $root$CONFIG ]]; then
    if cmp -s -- "$config_src" "$root$CONFIG"; then
        say "$CONFIG is already the shipped one"
    else
        run install -m 0640 "$config_src" "$root$CONFIG.new"
        say "kept your $CONFIG; the shipped one is $CONFIG.new (diff -u $CONFIG $CONFIG.new)"
    fi
else
    run install -m 0640 "$config_src" "$root$CONFIG"
    # The daemon runs as wormd and must read it; nobody else needs to.
    run_system chown "root:$USER_NAME" "$CONFIG"
fi

# --- unit and udev rule (ours: always replaced; local changes belong in drop-ins) -------------
run install -d -m 0755 "$root$UNIT_DIR" "$root$RULES_DIR"
run install -m 0644 "$unit_src" "$root$UNIT_DIR/$UNIT_NAME"
if [[ -n $adapter_serial && $dry_run == 1 ]]; then
    run install -m 0644 "$rules_src" "$root$RULES_DIR/$RULES_NAME"
    say "(with ATTRS{serial}==\"$adapter_serial\" in place of SET-ADAPTER-SERIAL)"
elif [[ -n $adapter_serial ]]; then
    rules_pinned=$(mktemp)
    trap 'rm -f -- "$rules_pinned"' EXIT
    sed -e "s/ATTRS{serial}==\"SET-ADAPTER-SERIAL\"/ATTRS{serial}==\"$adapter_serial\"/" \
        -- "$rules_src" >"$rules_pinned"
    grep -qF "ATTRS{serial}==\"$adapter_serial\"" -- "$rules_pinned" ||
        die "$rules_src has no SET-ADAPTER-SERIAL placeholder to pin the adapter with"
    run install -m 0644 "$rules_pinned" "$root$RULES_DIR/$RULES_NAME"
    say "the udev rule pins the adapter with serial number $adapter_serial"
else
    run install -m 0644 "$rules_src" "$root$RULES_DIR/$RULES_NAME"
    say "warning: the udev rule matches no adapter until its serial number is set: plug the" \
        "adapter in, read it (udevadm info --attribute-walk --name=/dev/ttyUSB0 | grep serial)" \
        "and rerun with --adapter-serial SERIAL, or edit $RULES_DIR/$RULES_NAME"
fi

# --- tell udev and systemd ----------------------------------------------------------------------
run_system udevadm control --reload-rules
# An adapter that is already plugged in gets its symlink and latency now, not at the next plug.
run_system udevadm trigger --action=add --subsystem-match=usb-serial --subsystem-match=tty
run_system systemctl daemon-reload
run_system systemctl enable "$UNIT_NAME"
if [[ $start == 1 ]]; then
    run_system systemctl restart "$UNIT_NAME"
fi

say "done. Operators who may use wormctl join group $USER_NAME: usermod -a -G $USER_NAME NAME"
if [[ $start == 0 ]]; then
    say "start it with: systemctl start $UNIT_NAME (it also starts at the next boot)"
fi
