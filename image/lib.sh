# shellcheck shell=bash
# Functions shared by scripts/build-image, scripts/boot-test, the steps and tests/test_image.py:
# the settings (image/defaults) and their validation, and the disk layout arithmetic. Sourced,
# never run; pure bash, no root and no disk access, so the tests can call each function alone.

EDGE_IMAGE_SECTOR=512           # bytes per sector in the partition table
EDGE_IMAGE_LABEL_ROOT=RASPIROOT # file-system labels, as Debian's own Raspberry Pi images name them
EDGE_IMAGE_LABEL_BOOT=RASPIFIRM

# say MESSAGE: one progress line, with the time since the build started (EDGE_IMAGE_T0, epoch
# seconds, which scripts/build-image exports to its steps) or else since this script started
say() {
  local t=$SECONDS
  if [ -n "${EDGE_IMAGE_T0:-}" ]; then t=$(( $(date +%s) - EDGE_IMAGE_T0 )); fi
  printf '[%02d:%02d] %s\n' $((t / 60)) $((t % 60)) "$*"
}

# die MESSAGE [CODE]: stop with a message on stderr (exit 1, or CODE)
die() { echo "${0##*/}: $1" >&2; exit "${2:-1}"; }

# settings_keys DEFAULTS: the keys of the defaults file, in order
settings_keys() { sed -n 's/^\([A-Z][A-Z0-9_]*\)=.*/\1/p' "$1"; }

# settings_load DEFAULTS [KEY=VALUE...]: defaults, then EDGE_IMAGE_<KEY> from the environment,
# then the arguments; exports each as EDGE_IMAGE_<KEY>. An unknown key is an error (exit 3).
settings_load() {
  local file=$1 line key value
  shift
  local -A seen=()
  while IFS= read -r line; do
    [[ $line =~ ^([A-Z][A-Z0-9_]*)=([^[:space:]#]*) ]] || continue
    key=${BASH_REMATCH[1]} value=${BASH_REMATCH[2]}
    seen[$key]=1
    local env="EDGE_IMAGE_$key"
    if [ -n "${!env+x}" ]; then value=${!env}; fi
    export "$env=$value"
  done < "$file"
  for line in "$@"; do
    [[ $line == *=* ]] || die "'$line' is not KEY=VALUE (keys: $(settings_keys "$file" | xargs))" 3
    key=${line%%=*} value=${line#*=}
    [ -n "${seen[$key]+x}" ] || die "unknown setting $key (keys: $(settings_keys "$file" | xargs))" 3
    export "EDGE_IMAGE_$key=$value"
  done
}

# _int VALUE LO HI: is VALUE a whole number in [LO, HI]?
_int() { [[ $1 =~ ^[0-9]+$ ]] && [ "${#1}" -le 9 ] && [ "$1" -ge "$2" ] && [ "$1" -le "$3" ]; }

# settings_validate DEFAULTS: check every EDGE_IMAGE_<KEY>; print one line per bad key (the key,
# the value, what is accepted) and return 3 if any is wrong.
settings_validate() {
  local key value want bad=0
  for key in $(settings_keys "$1"); do
    local env="EDGE_IMAGE_$key"
    value=${!env-}
    want=""
    case $key in
      SUITE) [ "$value" = bookworm ] || want="bookworm" ;;
      ARCH) [ "$value" = arm64 ] || want="arm64" ;;
      MIRROR|SECURITY_MIRROR)
        [[ $value =~ ^https?://[^[:space:]\"\']+$ ]] || want="an http:// or https:// URL" ;;
      HOSTNAME)
        [[ $value =~ ^[a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?$ ]] ||
          want="a host name label: a-z, 0-9 and inner '-', at most 63 characters" ;;
      TIMEZONE)
        if ! [[ $value =~ ^[A-Za-z0-9_+-]+(/[A-Za-z0-9_+-]+)*$ ]]; then
          want="a zone name such as Etc/UTC or Europe/Berlin"
        elif [ -d /usr/share/zoneinfo ] && [ ! -f "/usr/share/zoneinfo/$value" ]; then
          want="a zone that exists under /usr/share/zoneinfo, such as Etc/UTC"
        fi ;;
      LOCALE) [[ $value =~ ^(C|C\.UTF-8|POSIX)$ ]] || want="C.UTF-8, C or POSIX (no locales package)" ;;
      FIRST_MB) _int "$value" 1 64 || want="a whole number of MiB from 1 to 64" ;;
      BOOT_MB) _int "$value" 64 2048 || want="a whole number of MiB from 64 to 2048" ;;
      ROOT_FREE_MB) _int "$value" 16 65536 || want="a whole number of MiB from 16 to 65536" ;;
      ROOT_INODE_SLACK) _int "$value" 0 10000000 || want="a whole number from 0 to 10000000" ;;
      COMPRESS) [[ $value =~ ^(xz|none)$ ]] || want="xz or none" ;;
      XZ_LEVEL) _int "$value" 0 9 || want="a whole number from 0 to 9" ;;
      OUT) [[ -n $value && $value != *[[:space:]]* ]] || want="a directory path without spaces" ;;
      CACHE) [[ $value == /* && $value != *[[:space:]]* ]] || want="an absolute path without spaces" ;;
      *) want="a key that image/lib.sh knows how to check" ;;
    esac
    if [ -n "$want" ]; then
      echo "setting $key='$value' is not valid: expected $want" >&2
      bad=1
    fi
  done
  [ "$bad" = 0 ] || return 3
}

# root_mb USED_KIB FILES FREE_MB INODE_SLACK: the size of the ext4 root file system, MiB, for a
# tree of USED_KIB (du -sk) holding FILES inodes: the contents plus 5 % (block rounding and
# directories), 256 bytes per inode, 40 MiB for the journal and group metadata, and FREE_MB of
# room for the first boot; rounded up to a multiple of 4 MiB.
root_mb() {
  local used_kib=$1 files=$2 free_mb=$3 slack=$4
  local kib=$(( used_kib + used_kib / 20 + (files + slack) / 4 + 40 * 1024 + free_mb * 1024 ))
  echo $(( (kib + 4 * 1024 - 1) / (4 * 1024) * 4 ))
}

# layout FIRST_MB BOOT_MB ROOT_MB: the MBR disk layout in sectors of 512 bytes, as
# "BOOT_START BOOT_SECTORS ROOT_START ROOT_SECTORS TOTAL_SECTORS". Both partitions start on a MiB
# boundary; the root partition ends the disk (first boot grows it to the card).
layout() {
  local per_mb=$(( 1024 * 1024 / EDGE_IMAGE_SECTOR ))
  local boot_start=$(( $1 * per_mb )) boot_size=$(( $2 * per_mb )) root_size=$(( $3 * per_mb ))
  local root_start=$(( boot_start + boot_size ))
  echo "$boot_start $boot_size $root_start $root_size $(( root_start + root_size ))"
}

# sfdisk_script FIRST_MB BOOT_MB ROOT_MB LABEL_ID: the partition table for sfdisk: MBR (the Pi 3
# needs it), partition 1 FAT32 LBA (type c, the firmware's), bootable; partition 2 Linux (83).
sfdisk_script() {
  local boot_start boot_size root_start root_size total
  read -r boot_start boot_size root_start root_size total < <(layout "$1" "$2" "$3")
  printf 'label: dos\nlabel-id: %s\nunit: sectors\n\n' "$4"
  printf 'start=%s, size=%s, type=c, bootable\n' "$boot_start" "$boot_size"
  printf 'start=%s, size=%s, type=83\n' "$root_start" "$root_size"
}

# edge_version: edge's version, read from the source (no import, so no Python packages needed)
edge_version() { sed -n 's/^__version__ = "\(.*\)"$/\1/p' edge/__init__.py; }

# list_file FILE: the entries of a list file (packages, wheels, modules) without comments
list_file() { sed -e 's/#.*//' -e 's/[[:space:]]*$//' -e '/^[[:space:]]*$/d' "$1"; }

# random_hex: 8 hex digits from /dev/urandom (FAT volume id, MBR disk identifier)
random_hex() { od -An -N4 -tx4 /dev/urandom | tr -d ' \n'; }

# make_boot_fs DIR IMAGE MB: a FAT32 file system image of MB MiB labelled RASPIFIRM, holding
# DIR's contents, written with mtools (no mount: this machine's kernel may have no vfat)
make_boot_fs() {
  rm -f "$2"
  mkfs.vfat -C -F 32 -n "$EDGE_IMAGE_LABEL_BOOT" -i "$(random_hex)" "$2" $(( $3 * 1024 )) >/dev/null
  if [ -n "$(ls -A "$1")" ]; then mcopy -i "$2" -s -p -m -Q "$1"/* ::; fi
}

# make_root_fs DIR IMAGE MB INODES: an ext4 image of MB MiB labelled RASPIROOT, populated from
# DIR by mkfs.ext4 -d (owners, modes and links as in DIR), with DIR's own mke2fs.conf if it has
# one (the target's defaults, not the host's)
make_root_fs() {
  local conf=${MKE2FS_CONFIG:-}
  [ ! -f "$1/etc/mke2fs.conf" ] || conf=$1/etc/mke2fs.conf
  rm -f "$2"
  MKE2FS_CONFIG=$conf mkfs.ext4 -q -F -t ext4 -L "$EDGE_IMAGE_LABEL_ROOT" -N "$4" -d "$1" "$2" "$3M"
}

# assemble_disk IMG FIRST_MB BOOT_MB ROOT_MB BOOT_FS ROOT_FS: the disk image, from the two file
# system images written at their offsets into a sparse file, and the MBR written by sfdisk
assemble_disk() {
  local img=$1 first=$2 boot_mb=$3 root_mb=$4
  local total
  read -r _ _ _ _ total < <(layout "$first" "$boot_mb" "$root_mb")
  rm -f "$img"
  truncate -s $(( total * EDGE_IMAGE_SECTOR )) "$img"
  dd if="$5" of="$img" bs=1M seek="$first" conv=notrunc,sparse status=none
  dd if="$6" of="$img" bs=1M seek=$(( first + boot_mb )) conv=notrunc,sparse status=none
  sfdisk_script "$first" "$boot_mb" "$root_mb" "0x$(random_hex)" |
    sfdisk --quiet --no-reread --no-tell-kernel "$img"
}
