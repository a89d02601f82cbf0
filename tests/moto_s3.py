"""A public-read S3 bucket like AV2's on a moto server: shared by the download tests and
``benchmarks/download_bucket.py`` (loopback only)."""

from __future__ import annotations

import json
from typing import Any


def public_bucket(endpoint: str, bucket: str) -> Any:
    """Create ``bucket`` on the S3 server at ``endpoint``, readable and listable by anyone
    (anonymous, as AV2's), and return a boto3 client for uploading into it (moto's dummy
    credentials)."""
    import boto3

    client = boto3.client(
        "s3",
        endpoint_url=endpoint,
        region_name="us-east-1",
        aws_access_key_id="testing",
        aws_secret_access_key="testing",
    )
    client.create_bucket(Bucket=bucket)
    policy = {
        "Version": "2012-10-17",
        "Statement": [
            {
                "Effect": "Allow",
                "Principal": "*",
                "Action": ["s3:GetObject", "s3:ListBucket"],
                "Resource": [f"arn:aws:s3:::{bucket}", f"arn:aws:s3:::{bucket}/*"],
            }
        ],
    }
    client.put_bucket_policy(Bucket=bucket, Policy=json.dumps(policy))
    return client
