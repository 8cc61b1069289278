"""The node framework every rigsplat node is built on: CountingNode and SlamNode (node_base),
declared parameters (parameters), QoS and message helpers (rosutil), input health (health).
It imports nothing of the nodes or of the rigsplat applications (cli, launch, bag tools)."""
