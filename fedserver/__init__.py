"""The federation server: an asyncio gRPC service that turns client updates into global models.

Layers, top to bottom: ``cli`` (flags, TOML, signals) -> ``transport`` (gRPC servicer, the only
module that imports the generated protobuf code; maps domain errors to status codes) ->
``coordinator`` (rounds, validation, strategy calls) -> ``store`` (SQLite metadata + atomically
written model files) and ``strategies`` (pure numpy aggregation math).
"""
