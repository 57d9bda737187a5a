"""Generated protobuf / gRPC code for the ``fedrl.v1`` wire contract (``proto/fedrl/v1``).

Do not edit: regenerate with ``python tools/gen_proto.py``. Only the transport module of each
side (``fedserver.transport``, ``fedclient.transport``) imports these modules.
"""
