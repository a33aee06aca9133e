import onnxruntime as ort, numpy as np, time
def sess(path, over=None):
    o=ort.SessionOptions(); o.intra_op_num_threads=1; o.inter_op_num_threads=1; o.log_severity_level=3
    o.enable_mem_pattern=False
    if over:
        for k,v in over.items(): o.add_free_dimension_override_by_name(k,v)
    return ort.InferenceSession(path,o,providers=['CPUExecutionProvider'])
M='/root/.cache/farsight/models/'
cases=[('centernet-heads.onnx',(1,512,512,3)),('centernet-heads.onnx',(1,256,832,3)),('centernet-heads.onnx',(1,160,512,3)),('nanodet.onnx',(1,3,256,832)),('nanodet.onnx',(1,3,416,416))]
for f,shape in cases:
    nhwc = shape[3]==3
    h,w=(shape[1],shape[2]) if nhwc else (shape[2],shape[3])
    d=sess(M+f); p=sess(M+f,{'height':h,'width':w})
    x=np.random.rand(*shape).astype(np.float32)
    name=d.get_inputs()[0].name
    for s in (d,p):
        for _ in range(3): s.run(None,{name:x})
    ratios=[]
    for i in range(40):
        order=(d,p) if i%2==0 else (p,d)
        t={}
        for s in order:
            t0=time.perf_counter(); s.run(None,{name:x}); t[id(s)]=time.perf_counter()-t0
        ratios.append(t[id(p)]/t[id(d)])
    print(f, shape, 'pinned/dynamic median of 40 paired calls %.3f (quartiles %.3f..%.3f)'%(np.median(ratios), np.percentile(ratios,25), np.percentile(ratios,75)), flush=True)
