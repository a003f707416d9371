description: Fault-free motor babbling.
events: []
