#!/usr/bin/env bash
# Builds (once, cached) a tiny QEMU guest whose kernel has SocketCAN + vcan, for hosts whose
# kernel has no CAN. Output: $GUEST_DIR/{vmlinuz,initrd.gz}. Needs: qemu-system-x86,
# busybox-static, cpio, kmod (Debian packages) and apt access for the kernel package.
set -euo pipefail
GUEST_DIR=${GUEST_DIR:-"$(cd "$(dirname "$0")/../.." && pwd)/.cache/vcan-guest"}
mkdir -p "$GUEST_DIR"
cd "$GUEST_DIR"
if [[ -f vmlinuz && -f initrd.gz ]]; then echo "guest: cached in $GUEST_DIR"; exit 0; fi

pkg=$(apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/{print $2; exit}')
pkg=${pkg:-linux-image-6.1.0-58-amd64}
kver=${pkg#linux-image-}
rm -rf kpkg && mkdir kpkg
(cd kpkg && apt-get download "$pkg" >/dev/null)
dpkg -x kpkg/*.deb kroot
depmod -b kroot "$kver"
cp "kroot/boot/vmlinuz-$kver" vmlinuz

rm -rf initramfs && mkdir -p initramfs/{bin,mods,proc,sys,dev,newroot}
cp /bin/busybox initramfs/bin/busybox
moddir="kroot/lib/modules/$kver"
# Order matters: each module after the ones it depends on.
mods=(virtio_ring virtio virtio_pci_legacy_dev virtio_pci_modern_dev virtio_pci netfs fscache
      9pnet 9pnet_virtio 9p can can-raw can-dev vcan)
for m in "${mods[@]}"; do
  f=$(find "$moddir" -name "$m.ko*" | head -1)
  [[ -n "$f" ]] || { echo "module $m not found (built in?)"; continue; }
  case "$f" in
    *.ko.xz) xz -dc "$f" > "initramfs/mods/$m.ko" ;;
    *.ko.zst) zstd -qdc "$f" > "initramfs/mods/$m.ko" ;;
    *) cp "$f" "initramfs/mods/$m.ko" ;;
  esac
done
printf '%s\n' "${mods[@]}" > initramfs/mods/order
cat > initramfs/init <<'INIT'
#!/bin/busybox sh
/bin/busybox --install -s /bin
mount -t proc proc /proc; mount -t sysfs sys /sys; mount -t devtmpfs dev /dev
for m in $(cat /mods/order); do [ -f /mods/$m.ko ] && insmod /mods/$m.ko; done
mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000 hostroot /newroot
stage2=$(sed -n 's/.*stage2=\([^ ]*\).*/\1/p' /proc/cmdline)
mount --move /proc /newroot/proc; mount --move /sys /newroot/sys; mount --move /dev /newroot/dev
exec switch_root /newroot /bin/sh "$stage2"
INIT
chmod +x initramfs/init
(cd initramfs && find . | cpio -o -H newc 2>/dev/null | gzip -1) > initrd.gz
rm -rf kpkg kroot initramfs
echo "guest: built kernel $kver in $GUEST_DIR"
