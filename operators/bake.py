"""(stub: being written)"""

classes = ()
