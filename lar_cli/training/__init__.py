"""What the neural and prior methods train with: typed configs, the shared epoch loop, the
hybrid loss, and the context a method's ``train`` receives."""
