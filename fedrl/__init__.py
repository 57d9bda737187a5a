"""What every part of fedrl shares: the wire layer and a few dependency-light helpers.

``fedrl.codec`` turns named numpy arrays into the byte payload both sides stream (and back),
``fedrl.wire`` converts its descriptions to protobuf and ``fedrl.v1`` holds the generated code;
``fedrl.errors`` is the refusal vocabulary of server and client; ``fedrl.options`` the one
validation idiom of configuration sections; ``fedrl.files`` atomic writes; ``fedrl.ids`` the
id rule; ``fedrl.outcomes`` what counts as a successful episode; ``fedrl.tomlfile`` TOML
reading. Nothing here imports the server, the robot side, the bridges or fedsim, and importing
this package imports nothing at all.
"""
