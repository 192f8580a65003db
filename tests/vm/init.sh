#!/bin/busybox sh
# /init of the amrbridge vcan test VM (packed into the initramfs by run_vcan_tests.py).
#
# Generic part only: load the modules, mount the host root (read-only 9p) and the
# results share (writable 9p), create vcan0, then run /mnt/share/guest.sh, which the
# host generates per run (it chroots into the host root and runs pytest).  Every
# step reports on the console with an "AMRBRIDGE-VM:" marker line that the host
# uses for its boot deadline and its diagnostics.  Whatever happens, we power off:
# a failure leaves no exit_status file and the host reports it.
/bin/busybox mkdir -p /bin /sbin /proc /sys /dev /tmp /run /mnt/root /mnt/share
/bin/busybox --install -s /bin
export PATH=/bin:/sbin
export HOME=/

say() { echo "AMRBRIDGE-VM: $*"; }
die() {
    say "FATAL: $*"
    [ -d /mnt/share/. ] && echo "$*" > /mnt/share/fatal 2>/dev/null
    sync
    poweroff -f
    sleep 5
}

mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
# Nothing is auto-loaded: the kernel's modprobe helper would look in this initramfs.
echo /bin/true > /proc/sys/kernel/modprobe

# Options from the kernel command line (set by the host).
DEBUG=0
ROOTCACHE=loose
for arg in $(cat /proc/cmdline); do
    case "$arg" in
        amrbridge.debug=*) DEBUG="${arg#*=}" ;;
        amrbridge.rootcache=*) ROOTCACHE="${arg#*=}" ;;
    esac
done
[ "$DEBUG" = 1 ] && set -x
say "init $(cut -d' ' -f1 /proc/uptime)s"

# modules.order lists the .ko files in dependency order (computed on the host).
while read -r mod; do
    [ -n "$mod" ] || continue
    insmod "/lib/modules/$mod" || say "warning: insmod $mod failed"
done < /lib/modules/modules.order
[ "$DEBUG" = 1 ] && say "modules: $(cut -d' ' -f1 /proc/modules | tr '\n' ' ')"

# virtio devices may probe asynchronously: retry the mounts for a few seconds.
mount9p() {  # tag dir opts
    i=0
    while ! mount -t 9p -o "trans=virtio,version=9p2000.L,msize=512000,$3" "$1" "$2" 2>/tmp/mount.err; do
        i=$((i + 1))
        [ $i -ge 50 ] && die "cannot mount 9p share '$1': $(cat /tmp/mount.err)"
        sleep 0.1
    done
}
mount9p results /mnt/share rw
mount9p hostroot /mnt/root "ro,cache=$ROOTCACHE"
say "mounted $(cut -d' ' -f1 /proc/uptime)s"

ip link set lo up || die "cannot bring up lo"
ip link add dev vcan0 type vcan || die "cannot create vcan0 (is vcan.ko loaded?)"
ip link set up vcan0 || die "cannot bring up vcan0"

# Writable scratch for the chroot (the host root is read-only).
R=/mnt/root
mkdir -p /mnt/host
mount -o bind $R /mnt/host  # a view of the host root without the mounts below
mount -t proc proc $R/proc || die "mount $R/proc"
mount -t sysfs sys $R/sys || die "mount $R/sys"
mount -t devtmpfs dev $R/dev || die "mount $R/dev"
mkdir -p $R/dev/pts $R/dev/shm
mount -t devpts devpts $R/dev/pts
mount -t tmpfs -o mode=1777 tmpfs $R/dev/shm
mount -t tmpfs -o mode=1777 tmpfs $R/tmp || die "mount $R/tmp"
mount -t tmpfs -o mode=755 tmpfs $R/run || die "mount $R/run"

# Host paths under /tmp or /run (a repo cloned to /tmp, say) would be hidden by the
# tmpfs mounts: the host lists them in the share and we bind them back.
if [ -f /mnt/share/keep_paths ]; then
    while read -r p; do
        [ -n "$p" ] || continue
        mkdir -p "$R$p" && mount -o bind "/mnt/host$p" "$R$p" || die "cannot bind $p into the chroot"
    done < /mnt/share/keep_paths
fi

[ -f /mnt/share/guest.sh ] || die "no guest.sh in the results share"
say "ready $(cut -d' ' -f1 /proc/uptime)s"
sh /mnt/share/guest.sh
rc=$?
echo "$rc" > /mnt/share/exit_status
sync
say "exit $rc $(cut -d' ' -f1 /proc/uptime)s"
poweroff -f
sleep 5
