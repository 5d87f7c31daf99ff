"""``bslam imu GT.tum --out imu.csv [...]``: simulate an IMU (gyro + accelerometer) along a ground-truth trajectory."""

from __future__ import annotations

from bslam.cli._args import positive_float


def register(sub) -> None:
    p = sub.add_parser("imu", help="simulate IMU samples from a ground-truth TUM trajectory (CSV)")
    p.add_argument("gt", metavar="GT.tum", help="ground-truth trajectory of the camera (TUM or Blender camera JSON)")
    p.add_argument("--out", required=True, help="output CSV (t, gyro xyz [rad/s], accel xyz [m/s^2], true biases)")
    p.add_argument("--seed", type=int, default=0,
                   help="random seed: the noise comes from its stream 'imu0' (bslam.seeding; same seed, same samples)")
    p.add_argument("--rate", type=positive_float, default=200.0, help="sample rate [Hz] (default 200)")
    p.add_argument("--ideal", action="store_true", help="no errors (noise-free samples)")
    m = p.add_argument_group("mounting and clock (defaults: bslam.imu.model's realistic mounting, no offset)")
    m.add_argument("--at-camera", action="store_true", help="put the IMU at the camera (T_cam_imu = identity)")
    m.add_argument("--time-offset", type=float, default=0.0,
                   help="Kalibr's timeshift_cam_imu [s]: t_imu = t_cam + offset (default 0)")
    m.add_argument("--margin", type=float, default=1.0, help="samples before the first / after the last pose [s]")
    e = p.add_argument_group("errors (defaults: EuRoC's ADIS16448)")
    e.add_argument("--gyro-noise", type=float, default=None, help="gyro white noise density [rad/s/sqrt(Hz)]")
    e.add_argument("--gyro-walk", type=float, default=None, help="gyro bias random walk [rad/s^2/sqrt(Hz)]")
    e.add_argument("--accel-noise", type=float, default=None, help="accel white noise density [m/s^2/sqrt(Hz)]")
    e.add_argument("--accel-walk", type=float, default=None, help="accel bias random walk [m/s^3/sqrt(Hz)]")
    e.add_argument("--gyro-bias-sigma", type=float, default=0.0, help="turn-on gyro bias std [rad/s]")
    e.add_argument("--accel-bias-sigma", type=float, default=0.0, help="turn-on accel bias std [m/s^2]")
    e.add_argument("--scale-sigma", type=float, default=0.0, help="scale-factor error std, both sensors [fraction]")
    e.add_argument("--misalignment-sigma", type=float, default=0.0, help="axis misalignment std, both sensors [rad]")
    p.set_defaults(func=_run)


def _run(args) -> int:
    import numpy as np

    from bslam.imu import ImuConfig, simulate_imu, write_imu_csv
    from bslam.imu.io import imu_sidecar_path
    from bslam.trajectory import read_blender_camera_json, read_tum

    traj = read_blender_camera_json(args.gt)[0] if str(args.gt).lower().endswith(".json") else read_tum(args.gt)
    from bslam.seeding import stream_rng

    cfg = ImuConfig(rate_hz=args.rate, time_offset_s=args.time_offset, margin_s=args.margin)
    if args.at_camera:
        cfg = cfg.replace(T_cam_imu=tuple(np.eye(4).ravel()))
    if args.ideal:
        cfg = cfg.ideal()
    else:
        changes = {k: v for k, v in (("gyro_noise_density", args.gyro_noise), ("gyro_random_walk", args.gyro_walk),
                                      ("accel_noise_density", args.accel_noise),
                                      ("accel_random_walk", args.accel_walk)) if v is not None}
        cfg = cfg.replace(**changes, gyro_bias_sigma=args.gyro_bias_sigma, accel_bias_sigma=args.accel_bias_sigma,
                          gyro_scale_sigma=args.scale_sigma, accel_scale_sigma=args.scale_sigma,
                          gyro_misalignment_sigma_rad=args.misalignment_sigma,
                          accel_misalignment_sigma_rad=args.misalignment_sigma)
    imu = simulate_imu(traj, cfg, rng=stream_rng(args.seed, "imu0"))
    write_imu_csv(args.out, imu)
    print(f"wrote {args.out}: {len(imu)} samples at {cfg.rate_hz:g} Hz over {imu.t_s[-1] - imu.t_s[0]:.3f} s "
          f"({imu.meta['kinematics']} kinematics; mounting and clock in {imu_sidecar_path(args.out)})")
    return 0
