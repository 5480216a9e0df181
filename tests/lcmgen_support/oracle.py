"""Oracle for tests/lcmgen_oracle.rs: lcm-gen 1.3.1's generated Python (on PYTHONPATH)
encodes values given as JSON, reports fingerprints, and decodes bytes back to JSON.

usage: oracle.py encode IN.json OUT.json   # [{type, value}] -> [{type, fingerprint, bytes}]
       oracle.py decode IN.json OUT.json   # [{type, bytes}] -> [{type, value, reencoded}|{type, error}]
       oracle.py fingerprint IN.json OUT.json   # [{type}] -> [{type, fingerprint}]

Floats travel as {"f": hex of the IEEE-754 double bits}, structs as
{"__struct": "pkg.name", "fields": {...}}.
"""
import importlib
import json
import struct
import sys


def lcm_class(name):
    module = importlib.import_module(name)
    return getattr(module, name.rsplit(".", 1)[-1])


def from_json(v):
    if isinstance(v, dict) and "__struct" in v:
        cls = lcm_class(v["__struct"])
        # Not cls(): 1.3.1's enum classes need a value, and its structs with enum
        # members fail in __init__. Every slot is set below.
        obj = cls.__new__(cls)
        for k, x in v["fields"].items():
            setattr(obj, k, from_json(x))
        return obj
    if isinstance(v, dict) and "f" in v:
        return struct.unpack(">d", bytes.fromhex(v["f"]))[0]
    if isinstance(v, list):
        return [from_json(x) for x in v]
    return v


def to_json(v):
    if hasattr(v, "__slots__") and hasattr(v, "_get_hash_recursive"):
        return {
            "__struct": type(v).__module__,
            "fields": {k: to_json(getattr(v, k)) for k in v.__slots__},
        }
    if isinstance(v, bool):
        return v
    if isinstance(v, float):
        return {"f": struct.pack(">d", v).hex()}
    if isinstance(v, (bytes, bytearray)):
        return list(v)
    if isinstance(v, (int, str)):
        return v
    # lists, tuples, and the map objects 1.3.1 returns for boolean arrays
    return [to_json(x) for x in v]


def main():
    mode, src, dst = sys.argv[1:4]
    with open(src) as f:
        cases = json.load(f)
    out = []
    for c in cases:
        cls = lcm_class(c["type"])
        if mode == "fingerprint":
            out.append({"type": c["type"], "fingerprint": "%016x" % cls._get_hash_recursive([])})
        elif mode == "encode":
            obj = from_json(c["value"])
            out.append({
                "type": c["type"],
                "fingerprint": "%016x" % cls._get_hash_recursive([]),
                "bytes": obj.encode().hex(),
            })
        else:
            data = bytes.fromhex(c["bytes"])
            try:
                obj = cls.decode(data)
                value = to_json(obj)
                reencoded = from_json(value).encode().hex()
                out.append({"type": c["type"], "value": value, "reencoded": reencoded})
            except Exception as e:  # reported to the Rust test, which decides
                out.append({"type": c["type"], "error": repr(e)})
    with open(dst, "w") as f:
        json.dump(out, f)


main()
