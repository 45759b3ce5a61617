# drivers._native: the per-frame recv/send of the sockets python-can opened (SocketCAN's CAN_RAW,
# udp_multicast's UDP socket), see drivers/fast_io.py, and the per-cycle frames' packer
# (frame_pack.cpp, see drivers/fast_frames.py). Plain POSIX sockets: no Pinocchio, no Eigen.
nanobind_add_module(drivers_native NB_STATIC NOMINSIZE bus_io.cpp frame_pack.cpp)
set_target_properties(drivers_native PROPERTIES OUTPUT_NAME _native)
install(TARGETS drivers_native LIBRARY DESTINATION drivers)
