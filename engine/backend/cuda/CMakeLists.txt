# The CUDA backend (issue 4) defines blurr_backend_cuda here.
