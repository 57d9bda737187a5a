"""Shared wire-level pieces of the fedrl framework.

``fedrl.codec`` turns named numpy arrays into the byte payload both sides stream (and back);
``fedrl.v1`` holds the generated protobuf code. Neither the server nor the client library
depends on the other's internals: this package is all they share.
"""
