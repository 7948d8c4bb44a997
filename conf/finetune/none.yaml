# Plain training (the default): every trainable parameter of the system is trained and checkpointed.
mode: none
