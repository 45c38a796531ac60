#!/bin/bash
# One headless PX4 SITL instance for the EDMPC SIL run, inside the jonasvautherin/px4-gazebo-headless image.
#
#   px4-sitl.sh INSTANCE PARTNER
#
# INSTANCE (0-based) is vehicle INSTANCE + 1: PX4 sets MAV_SYS_ID = INSTANCE + 1 and sends its offboard
# MAVLink stream from UDP 14580 + INSTANCE to PARTNER:14540 + INSTANCE (the plant's MAVSDK listens there).
# PARTNER is the plant's host name; the image's edit_rcS.bash wants an IPv4 address, so it is resolved here.
# Physics: PX4's built-in SIH simulator (airframe sihsim_quadx), no Gazebo; set PX4_SIM_MODEL to change it.
set -euo pipefail

if [ "$#" -ne 2 ] || ! [[ "$1" =~ ^[0-9]+$ ]]; then
    echo "usage: $0 INSTANCE PARTNER_HOST" >&2
    exit 2
fi
instance=$1
partner=$2

ip=$(getent ahostsv4 "$partner" | awk 'NR == 1 { print $1 }')
if [ -z "$ip" ]; then
    echo "px4-sitl: cannot resolve $partner to an IPv4 address" >&2
    exit 1
fi
echo "px4-sitl: instance $instance (MAV_SYS_ID $((instance + 1))) sends MAVLink to $ip:$((14540 + instance))"

# Point both MAVLink links (GCS and offboard) of px4-rc.mavlink at the partner.
set +u  # the image's script is not written for nounset
source "${WORKSPACE_DIR:-/root}/edit_rcS.bash" "$ip" "$ip"
set -u

cd "${FIRMWARE_DIR:-/root/Firmware}/build/px4_sitl_default/rootfs"
export PX4_SIM_MODEL=${PX4_SIM_MODEL:-sihsim_quadx}
exec ../bin/px4 -i "$instance" -d ../etc
