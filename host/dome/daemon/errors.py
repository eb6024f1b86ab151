"""The JSON-RPC error codes domed answers with (docs/api.md, "Errors"), and the exception its methods raise."""
from __future__ import annotations

PARSE_ERROR, INVALID_REQUEST, METHOD_NOT_FOUND, INVALID_PARAMS, INTERNAL = -32700, -32600, -32601, -32602, -32603
BUSY, NOT_FOUND, DEVICE, UNAUTHORIZED, NOT_AVAILABLE = -32000, -32001, -32002, -32003, -32004


class RpcError(Exception):
    def __init__(self, code: int, message: str, data=None):
        super().__init__(message)
        self.code, self.message, self.data = code, message, data
