"""The wire: CAN database, frame codecs, the bus transports, the hub and the bench protocol."""
