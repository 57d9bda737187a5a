"""A slow-loris attacker, run as its own process by test_attacks.py so that the memory the
test measures is the server's alone.

    python slowloris.py TARGET TOKENS_JSON STREAMS_PER_IDENTITY MODEL_FLOATS

Every stream (each identity on a connection of its own) sends an upload header and all of
the model but its last 64 KiB chunk, then stalls (what holds the most of a naive server).
Prints a JSON list of the status codes the streams ended with (SERVER_ERROR: the server's
handler raised, as opposed to the transport resetting a stream the server refused).
"""

from __future__ import annotations

import asyncio
import json
import sys
from collections.abc import AsyncIterator

import grpc
import numpy as np

from fedrl.codec import iter_chunks, prepare
from fedrl.v1 import federation_pb2 as pb
from fedrl.v1 import federation_pb2_grpc as pb_grpc
from fedrl.wire import meta_to_pb


async def main(target: str, tokens: dict[str, str], streams: int, floats: int) -> list[str]:
    meta, views = prepare({"w": np.ones(floats, np.float32)})
    chunks = list(iter_chunks(views, 64 << 10))[:-1]

    async def stall(channel: grpc.aio.Channel, cid: str, n: int) -> str:
        header = pb.UpdateHeader(
            client_id=cid,
            update_id=f"{cid}-{n}",
            kind=pb.UPDATE_KIND_TRAINED,
            base_version=0,
            num_samples=1,
            payload=meta_to_pb(meta),
        )

        async def gen() -> AsyncIterator[pb.UpdateChunk]:
            yield pb.UpdateChunk(header=header)
            for chunk in chunks:
                yield pb.UpdateChunk(data=chunk)
            await asyncio.sleep(60)  # never finishes

        metadata = (("authorization", f"Bearer {tokens[cid]}"),)
        try:
            stub = pb_grpc.FederationStub(channel)  # type: ignore[no-untyped-call]
            await stub.UploadUpdate(gen(), timeout=30, metadata=metadata)
        except grpc.aio.AioRpcError as exc:
            if "internal server error" in (exc.details() or ""):
                return "SERVER_ERROR"  # the server's handler failed: a bug
            return str(exc.code().name)
        return "OK"

    channels = {
        cid: grpc.aio.insecure_channel(target, options=[("grpc.use_local_subchannel_pool", 1)])
        for cid in tokens
    }
    try:
        return await asyncio.gather(
            *(stall(channels[cid], cid, n) for cid in tokens for n in range(streams))
        )
    finally:
        for channel in channels.values():
            await channel.close()


if __name__ == "__main__":
    codes = asyncio.run(
        main(sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]))
    )
    print(json.dumps(codes))
