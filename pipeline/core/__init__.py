"""The base every layer speaks: errors, sample blocks and events, the wire schema, the Zenoh
transport, and the site file (validated configuration). Depends on nothing else of bridgeid."""
