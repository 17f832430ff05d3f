#!/opt/moto/bin/python
"""Creates the bucket on the S3 test server (what compose.yaml's s3-init does with MinIO's
`mc mb`), and for the multi-host test lists a campaign's objects with their sha256.

    s3-bucket.py create ENDPOINT BUCKET         retries until the server answers (60 s)
    s3-bucket.py digests ENDPOINT BUCKET PREFIX  one JSON object: key below PREFIX -> sha256
    s3-bucket.py get ENDPOINT BUCKET KEY         the object's bytes on stdout
"""
import hashlib
import json
import sys
import time

import boto3
from botocore.config import Config


def client(endpoint):
    return boto3.client(
        "s3",
        endpoint_url=endpoint,
        region_name="us-east-1",
        aws_access_key_id="test",
        aws_secret_access_key="test",
        config=Config(retries={"max_attempts": 1}),
    )


def create(endpoint, bucket):
    deadline = time.monotonic() + 60
    while True:
        try:
            c = client(endpoint)
            if bucket not in [b["Name"] for b in c.list_buckets().get("Buckets", [])]:
                c.create_bucket(Bucket=bucket)
            print(f"bucket {bucket} ready at {endpoint}")
            return
        except Exception as e:  # the server may not listen yet
            if time.monotonic() > deadline:
                raise SystemExit(f"s3-bucket.py: {endpoint} did not answer within 60 s: {e}")
            time.sleep(0.5)


def digests(endpoint, bucket, prefix):
    c = client(endpoint)
    out = {}
    for page in c.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix):
        for o in page.get("Contents", []):
            body = c.get_object(Bucket=bucket, Key=o["Key"])["Body"].read()
            out[o["Key"][len(prefix):]] = hashlib.sha256(body).hexdigest()
    print(json.dumps(out, sort_keys=True))


def get(endpoint, bucket, key):
    sys.stdout.buffer.write(client(endpoint).get_object(Bucket=bucket, Key=key)["Body"].read())


if __name__ == "__main__":
    cmd, args = sys.argv[1], sys.argv[2:]
    {"create": create, "digests": digests, "get": get}[cmd](*args)
