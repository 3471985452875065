"""The table of protocol-v1 services: each key's request and reply schema and the method that serves it,
and which run on the light and the long pools."""


class ServiceTable:
    #: service key (relative to the namespace) -> (request schema, reply schema, method name)
    TABLE = {
        "info": ("Empty", "Info", "info"),
        "demos/add": ("Demo", "IdReply", "demos_add"),
        "demos/list": ("DemoListRequest", "DemoList", "demos_list"),
        "demos/get": ("IdRequest", "Demo", "demos_get"),
        "demos/delete": ("IdRequest", "IdReply", "demos_delete"),
        "learn": ("LearnRequest", "LearnReply", "learn"),
        "models/list": ("Empty", "ModelList", "models_list"),
        "models/get": ("IdRequest", "ModelGet", "models_get"),
        "models/delete": ("IdRequest", "IdReply", "models_delete"),
        "models/activate": ("IdRequest", "ModelReply", "models_activate"),
        "models/update": ("ModelUpdate", "ModelReply", "models_update"),
        "models/put": ("ModelPut", "ModelReply", "models_put"),
        "recognize": ("RecognizeRequest", "RecognizeReply", "recognize"),
        "plan": ("PlanRequest", "Plan", "plan"),
        "check": ("CheckRequest", "CheckReport", "check"),
        "retime": ("RetimeRequest", "RetimeReply", "retime"),
        "executions/list": ("Empty", "ExecutionList", "list_executions"),
        "ik": ("IkRequest", "IkReply", "ik"),
        "record/start": ("RecordStart", "RecordStartReply", "record_start"),
        "record/stop": ("RecordStop", "RecordStopReply", "record_stop"),
        "record/cancel": ("RecordCancel", "RecordCancelReply", "record_cancel"),
        "execute": ("ExecuteRequest", "ExecuteReply", "execute"),
        "plans/list": ("PlanListRequest", "PlanList", "plans_list"),
        "plans/get": ("IdRequest", "Plan", "plans_get"),
        "plans/delete": ("IdRequest", "IdReply", "plans_delete"),
        "scene/get": ("Empty", "Scene", "scene_get"),
        "scene/set": ("SceneSet", "SceneReply", "scene_set"),
        "scene/add": ("SceneAdd", "SceneReply", "scene_add"),
        "scene/remove": ("SceneRemove", "SceneReply", "scene_remove"),
        "refine": ("RefineRequest", "RefineReply", "refine"),
        "refine/start": ("RefineRequest", "RefineCandidates", "refine_start"),
        "refine/tell": ("RefineTell", "RefineCandidates", "refine_tell"),
        "refine/stop": ("RefineStop", "RefineReply", "refine_stop"),
    }
    #: wildcard services: key pattern (relative) -> (request schema, reply schema, method); the method gets the key
    PATTERNS = {
        "robots/*/describe": ("DescribeRequest", "RobotDescription", "describe"),
        "executions/*/cancel": ("Empty", "CancelReply", "cancel_execution"),
        "executions/*/retarget": ("RetargetRequest", "RetargetReply", "retarget_execution"),
    }

    #: cheap services, served by threads of their own so heavy requests never queue them
    LIGHT = {"info", "demos/list", "demos/get", "models/list", "models/get", "scene/get", "record/cancel",
             "plans/list", "plans/get", "executions/list",
             "robots/*/describe", "executions/*/cancel"}

    #: services whose requests hold only ids and small fields: a payload over SMALL_PAYLOAD is refused as
    #: too_large before it is decoded (a 2 MB ``info`` of two million empty maps took 5 s to decode and validate)
    SMALL = {"info", "demos/list", "demos/get", "demos/delete", "models/list", "models/get", "models/delete",
             "models/activate", "plans/list", "plans/get", "plans/delete", "scene/get", "scene/remove",
             "record/stop", "record/cancel", "refine/stop",
             "robots/*/describe", "executions/*/cancel", "executions/*/retarget", "executions/list"}
    SMALL_PAYLOAD = 65536

    #: long services: a pool of their own with a bounded queue (a full queue answers conflict "busy")
    LONG = {"refine", "refine/start", "refine/tell", "refine/stop", "learn", "ik", "recognize", "record/stop",
            "models/update"}
    #: of those, the operator's teaching: a thread and queue of their own (a viewer's ik never queues them)
    TEACH = {"learn", "record/stop", "models/update"}

