"""Knowledge transfer: messages, the student proxy, localisers, transports."""
