#!/usr/bin/env python3
"""Send a depth sensor's point cloud to a pushgen policy server and print the push.

The policy server is `pushgen-trainer serve-policy --checkpoint ... --listen ADDR`; its
protocol is proto/pushgen/policy/v1/policy.proto, compiled here at start-up with grpcio-tools
(so nothing generated is kept in the repository).

The cloud is N x 3 float32 in the sensor's optical frame (x to the image's right, y down, z
along the optical axis, metres): a `.npy` file, or raw little-endian float32, 3 a point
(`pushgen render --out DIR` writes DIR/point_cloud.f32 and the fingertip in
DIR/point_cloud.json). The sensor is the camera the policy was trained with unless --eye and
--target say where it is. Prints one JSON object: the push (world frame, m), the cuboid
pixels the server found and how it sorted the points.

    python act_client.py --endpoint 127.0.0.1:7090 --token-file token \
        --cloud DIR/point_cloud.f32 --fingertip=-0.1,-0.05

(write `--fingertip=X,Y` with the `=`: a negative X would otherwise read as an option).
"""

import argparse
import json
import os
import sys
import tempfile

import grpc
import numpy as np
from grpc_tools import protoc

HERE = os.path.dirname(os.path.abspath(__file__))
PROTO_ROOT = os.path.join(HERE, "..", "..", "proto", "proto")
PROTO = "pushgen/policy/v1/policy.proto"


def load_stubs(out_dir):
    """Compiles policy.proto into out_dir and imports its messages and service stub."""
    status = protoc.main(
        ["grpc_tools.protoc", f"-I{PROTO_ROOT}", f"--python_out={out_dir}",
         f"--grpc_python_out={out_dir}", os.path.join(PROTO_ROOT, PROTO)]
    )
    if status != 0:
        sys.exit(f"act_client: protoc failed on {PROTO} ({status})")
    sys.path.insert(0, out_dir)
    from pushgen.policy.v1 import policy_pb2, policy_pb2_grpc  # noqa: E402

    return policy_pb2, policy_pb2_grpc


def read_cloud(path):
    """N x 3 float32 points from a .npy file or raw little-endian float32."""
    if path.endswith(".npy"):
        points = np.load(path).astype(np.float32)
    else:
        points = np.fromfile(path, dtype="<f4")
        if points.size % 3:
            sys.exit(f"act_client: {path} holds {points.size} floats, not whole points")
    return points.reshape(-1, 3)


def xyz(text):
    values = [float(v) for v in text.split(",")]
    return values


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--endpoint", default="127.0.0.1:7090", help="host:port of the server")
    p.add_argument("--token-file", required=True, help="file holding the bearer token")
    p.add_argument("--cloud", required=True, help=".npy or raw float32 file of N x 3 points")
    p.add_argument("--fingertip", required=True, type=xyz,
                   help="x,y on the table, world frame, m (write --fingertip=X,Y)")
    p.add_argument("--eye", type=xyz, help="x,y,z of the sensor's optical centre, world frame")
    p.add_argument("--target", type=xyz, help="x,y,z of a point on its optical axis")
    p.add_argument("--ca", help="PEM of the CA to trust (the server serves TLS)")
    a = p.parse_args()
    if len(a.fingertip) != 2 or (a.eye is None) != (a.target is None):
        sys.exit("act_client: --fingertip is x,y; --eye and --target go together, x,y,z each")

    with open(a.token_file) as f:
        token = f.read().strip()
    points = read_cloud(a.cloud)
    with tempfile.TemporaryDirectory() as out:
        pb, pb_grpc = load_stubs(out)
        cloud = pb.PointCloud(xyz=points.ravel().tolist())
        if a.eye is not None:
            cloud.sensor.eye.CopyFrom(pb.Vec3(x=a.eye[0], y=a.eye[1], z=a.eye[2]))
            cloud.sensor.target.CopyFrom(pb.Vec3(x=a.target[0], y=a.target[1], z=a.target[2]))
        request = pb.ActRequest(
            point_cloud=cloud, fingertip=pb.Vec2(x=a.fingertip[0], y=a.fingertip[1])
        )
        options = [("grpc.max_send_message_length", 64 * 1024 * 1024)]
        if a.ca:
            with open(a.ca, "rb") as f:
                channel = grpc.secure_channel(
                    a.endpoint, grpc.ssl_channel_credentials(f.read()), options
                )
        else:
            channel = grpc.insecure_channel(a.endpoint, options)
        with channel:
            stub = pb_grpc.PushPolicyStub(channel)
            try:
                answer = stub.Act(
                    request, metadata=[("authorization", f"Bearer {token}")], timeout=30
                )
            except grpc.RpcError as e:
                sys.exit(f"act_client: {e.code().name}: {e.details()}")
    print(json.dumps({
        "push": [answer.push.x, answer.push.y],
        "cuboid_pixels": answer.cuboid_pixels,
        "points": answer.cloud.points,
        "table": answer.cloud.table,
        "fingertip": answer.cloud.fingertip,
        "outside_image": answer.cloud.outside_image,
        "occluded": answer.cloud.occluded,
    }))


if __name__ == "__main__":
    main()
